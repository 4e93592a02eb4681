"""Benchmark of Gaussian merging and mesh extraction on the synthetic ray-cast views of
:mod:`polysense.bench.synthetic_scene` (no trained model needed).

``python -m polysense.bench.bench_merge`` (or :func:`main`) writes ``docs/bench_merge.md`` and
``docs/bench_merge.png``: merge / TSDF-mesh time and peak memory against the number of
views (1-32) and against the resolution, and the merged vs pixel-aligned count curves.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import torch

from polysense.bench import synthetic_scene as scene

# --- benchmark -----------------------------------------------------------------------------------


def _rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _peak_rss_increase_mib(fn) -> float:
    """Peak resident-memory increase (MiB) while fn() runs, sampled every millisecond (Linux /proc)."""
    if not os.path.exists("/proc/self/statm"):
        return float("nan")
    base = _rss_mib()
    peak = [base]
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            peak[0] = max(peak[0], _rss_mib())
            time.sleep(0.001)

    t = threading.Thread(target=sample, daemon=True)
    t.start()
    try:
        fn()
    finally:
        done.set()
        t.join()
    return max(peak[0], _rss_mib()) - base


def _timed(fn, repeats: int = 3) -> tuple[float, float]:
    """(best wall time s, peak resident-memory increase MiB) of fn()."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best, _peak_rss_increase_mib(fn)


def run_benchmark(
    view_counts=(1, 2, 4, 8, 16, 32), resolutions=(64, 96, 128), base_res: int = 96, mesh_res: int = 96
) -> dict:
    """Times merge / TSDF mesh against views (at ``base_res``) and resolution (8 views)."""
    from polysense.model.reconstruction.merge import merge_gaussians
    from polysense.model.reconstruction.mesh_extract import MeshConfig, extract_mesh

    mesh = scene.bumpy_sphere_mesh()
    rows_views, rows_res = [], []
    K, wfc = scene.orbit_cameras(max(view_counts), base_res)
    views = scene.raycast_views(mesh, K, wfc, base_res)
    mcfg = MeshConfig(resolution=mesh_res)
    for v in view_counts:
        g = scene.pixel_gaussians_from_views(views, list(range(v)))
        t_merge, mem_merge = _timed(lambda g=g: merge_gaussians(g))
        merged = merge_gaussians(g)

        t_mesh, mem_mesh = _timed(
            lambda v=v: extract_mesh(
                views.depth_z[:v],
                views.K_px[:v],
                views.cam0_from_cam[:v],
                views.foreground[:v],
                views.colors_rgb[:v],
                mcfg,
            ),
            repeats=1,
        )
        rows_views.append(
            {"views": v, "pixel_count": len(g), "merged_count": len(merged), "merge_s": t_merge, "merge_peak_mib": mem_merge,
             "mesh_s": t_mesh, "mesh_peak_mib": mem_mesh}
        )  # fmt: skip
    for res in resolutions:
        K, wfc = scene.orbit_cameras(8, res)
        vr = scene.raycast_views(mesh, K, wfc, res)
        g = scene.pixel_gaussians_from_views(vr)
        t_merge, mem_merge = _timed(lambda g=g: merge_gaussians(g))
        t_mesh, _ = _timed(
            lambda vr=vr: extract_mesh(vr.depth_z, vr.K_px, vr.cam0_from_cam, vr.foreground, vr.colors_rgb, mcfg),
            repeats=1,
        )
        rows_res.append(
            {
                "resolution": res,
                "pixel_count": len(g),
                "merged_count": len(merge_gaussians(g)),
                "merge_s": t_merge,
                "merge_peak_mib": mem_merge,
                "mesh_s": t_mesh,
            }
        )
    return {"mesh": "bumpy sphere (synthetic_scene.bumpy_sphere_mesh)", "base_resolution": base_res, "mesh_resolution": mesh_res,
            "torch_threads": torch.get_num_threads(), "vs_views": rows_views, "vs_resolution": rows_res}  # fmt: skip


def write_report(result: dict, out_dir: Path) -> None:
    """docs/bench_merge.md + docs/bench_merge.png from :func:`run_benchmark`'s result."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    rv, rr = result["vs_views"], result["vs_resolution"]
    lines = [
        "# Gaussian merging and mesh extraction benchmark",
        "",
        f"Synthetic input: exact ray-cast depth of a {result['mesh']}, pixel-aligned Gaussians built by "
        f"`synthetic_scene.pixel_gaussians_from_views`; {result['torch_threads']} torch threads; CPU. "
        "Regenerate with `python -m polysense.bench.bench_merge`. Times are the best of 3 (merge) or one run "
        "(mesh); memory is the peak increase of the process's resident set while the call runs "
        "(sampled every ms from /proc; allocator reuse can hide part of it, so read it as a lower bound).",
        "",
        f"## Against the number of views ({result['base_resolution']}², TSDF grid {result['mesh_resolution']}³)",
        "",
        "| views | pixel-aligned | merged | merge (ms) | merge peak (MiB) | mesh (ms) | mesh peak (MiB) |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rv:
        lines.append(
            f"| {r['views']} | {r['pixel_count']} | {r['merged_count']} | {1e3 * r['merge_s']:.1f} | {r['merge_peak_mib']:.1f} | "
            f"{1e3 * r['mesh_s']:.0f} | {r['mesh_peak_mib']:.0f} |"
        )
    lines += [
        "",
        "## Against the resolution (8 views)",
        "",
        "| resolution | pixel-aligned | merged | merge (ms) | merge peak (MiB) | mesh (ms) |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rr:
        lines.append(
            f"| {r['resolution']}² | {r['pixel_count']} | {r['merged_count']} | {1e3 * r['merge_s']:.1f} | {r['merge_peak_mib']:.1f} | {1e3 * r['mesh_s']:.0f} |"
        )
    (out_dir / "bench_merge.md").write_text("\n".join(lines) + "\n")

    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    v = [r["views"] for r in rv]
    ax[0].plot(v, [1e3 * r["merge_s"] for r in rv], "o-", label="merge (batch)")
    ax[0].plot(v, [1e3 * r["mesh_s"] for r in rv], "^-", label="TSDF mesh")
    ax[0].set(xlabel="views", ylabel="ms", title="time vs views", xscale="log", yscale="log")
    ax[0].legend()
    ax[1].plot(v, [r["pixel_count"] for r in rv], "o-", label="pixel-aligned")
    ax[1].plot(v, [r["merged_count"] for r in rv], "s-", label="merged")
    ax[1].set(xlabel="views", ylabel="Gaussians", title="count vs views", xscale="log", yscale="log")
    ax[1].legend()
    res = [r["resolution"] for r in rr]
    ax[2].plot(res, [1e3 * r["merge_s"] for r in rr], "o-", label="merge")
    ax[2].plot(res, [1e3 * r["mesh_s"] for r in rr], "^-", label="mesh")
    ax[2].set(xlabel="resolution (px)", ylabel="ms", title="time vs resolution (8 views)")
    ax[2].legend()
    fig.tight_layout()
    fig.savefig(out_dir / "bench_merge.png", dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and write docs/bench_merge.{md,png} (``--quick`` for a tiny smoke run)."""
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent / "docs")
    p.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    a = p.parse_args(argv)
    if a.quick:
        result = run_benchmark(view_counts=(1, 2), resolutions=(32,), base_res=32, mesh_res=32)
    else:
        result = run_benchmark()
    write_report(result, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
