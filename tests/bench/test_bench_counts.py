"""bench_counts: its meshes and its report (the Cycles renders + real model run in `polysense bench counts`)."""

import trimesh

from polysense.bench import bench_counts as B


def test_meshes_are_a_cube_and_a_detailed_shape_of_equal_size(tmp_path):
    paths = B._write_meshes(tmp_path)
    cube, detailed = (trimesh.load(paths[k], force="mesh") for k in ("cube", "detailed"))
    assert len(cube.faces) == 12 and len(detailed.faces) > 1000
    assert abs(cube.extents.max() - 1.0) < 1e-6 and abs(detailed.extents.max() - 1.0) < 0.05


def test_report_states_the_ratios(tmp_path):
    row = lambda a, b, c: {  # noqa: E731
        "1 view": {"merged": a, "pixel_aligned": 4096, "views_left_out": 0},
        "same image twice": {"merged": b, "pixel_aligned": 8192, "views_left_out": 0},
        "8 views": {"merged": c, "pixel_aligned": 32768, "views_left_out": 0},
    }
    B.write_report(
        {"resolution": 128, "checkpoint": "x", "rows": {"cube": row(100, 102, 140), "detailed": row(200, 200, 260)}},
        tmp_path / "c.md",
    )
    md = (tmp_path / "c.md").read_text()
    assert "same image twice / once = 1.020" in md and "8 views / 1 view = 1.40" in md
    assert "cube / detailed merged count per input: 0.50, 0.51, 0.54" in md
    assert (tmp_path / "c.json").is_file()
