"""The Blender extension, installed from the built zip into a throwaway Blender user folder.

Every check runs in its own bpy process (tests/addon/blender_driver.py) with BLENDER_USER_RESOURCES set to
a temp dir before bpy is imported, so nothing touches the real Blender config.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import plyfile
import pytest
from conftest import require

from polysense.core import frames
from polysense.core import gaussian_ply as gp

pytestmark = pytest.mark.blender
DRIVER = Path(__file__).with_name("blender_driver.py")
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def ext_zip(tmp_path_factory) -> str:
    require("bpy")
    sys.path.insert(0, str(REPO / "addon"))
    try:
        import build_extension
    finally:
        sys.path.pop(0)
    return str(build_extension.build(tmp_path_factory.mktemp("dist"), copy_wheel_to_source=False))


def run_check(tmp_path: Path, check: str, *args, timeout: float = 300) -> str:
    user = tmp_path / "blender_user"
    user.mkdir(exist_ok=True)
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(user)}
    proc = subprocess.run([sys.executable, str(DRIVER), check, *map(str, args)], env=env, capture_output=True,
                          text=True, timeout=timeout)  # fmt: skip
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0 and f"CHECK_DONE {check}" in proc.stdout, out[-6000:]
    return out


def plyfile_gaussians(path: Path, rng: np.random.Generator, n: int, degree: int, drop=()) -> np.ndarray:
    """Independent 3DGS writer (plyfile)."""
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(gp.F_REST_COUNT_FOR_DEGREE[degree])]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    arr = np.zeros(n, dtype=[(nm, "f4") for nm in names if nm not in drop])
    for nm in arr.dtype.names:
        if not nm.startswith("n"):
            arr[nm] = rng.normal(size=n)
    for i in range(3):
        if f"scale_{i}" in arr.dtype.names:
            arr[f"scale_{i}"] = rng.normal(-4.0, 0.5, n)
    plyfile.PlyData([plyfile.PlyElement.describe(arr, "vertex")]).write(str(path))
    return arr


@pytest.mark.parametrize("degree", [0, 3])
def test_import_export_matches_independent_writer(tmp_path, ext_zip, rng, degree):
    src = tmp_path / f"deg{degree}.ply"
    plyfile_gaussians(src, rng, 500, degree)
    run_check(tmp_path, "import_export", ext_zip, src, tmp_path / "back.ply", degree)


def test_native_ply_import_object_exports(tmp_path, ext_zip, rng):
    src = tmp_path / "native.ply"
    plyfile_gaussians(src, rng, 300, 3)
    run_check(tmp_path, "native_import_exports", ext_zip, src, tmp_path / "back.ply")


def test_bad_files_rejected_scene_unchanged(tmp_path, ext_zip, rng):
    mesh_ply = tmp_path / "plain_mesh.ply"
    v = np.array([(0, 0, 0), (1, 0, 0), (0, 1, 0)], dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    f = np.array([([0, 1, 2],)], dtype=[("vertex_indices", "i4", (3,))])
    plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex"), plyfile.PlyElement.describe(f, "face")]).write(
        str(mesh_ply)
    )
    cut = tmp_path / "truncated.ply"
    plyfile_gaussians(cut, rng, 100, 3)
    cut.write_bytes(cut.read_bytes()[:-100])
    no_scale = tmp_path / "no_scale.ply"
    plyfile_gaussians(no_scale, rng, 20, 0, drop=("scale_1",))
    out = run_check(tmp_path, "rejects", ext_zip, mesh_ply, "not a 3DGS PLY", cut, "truncated", no_scale, "scale_1")
    assert "REJECT_OK 3" in out


def test_register_unregister_register_leaves_nothing(tmp_path, ext_zip):
    run_check(tmp_path, "register_cycle", ext_zip)


def _blob_gaussians(path: Path, rng: np.random.Generator, n: int = 1500) -> None:
    """A dense ball of radius 0.5 at the origin (Z up world), opaque red-ish Gaussians."""
    d = rng.normal(size=(n, 3))
    means = d / np.linalg.norm(d, axis=1, keepdims=True) * 0.5 * rng.uniform(0.6, 1.0, (n, 1)) ** (1 / 3)
    gp.write_gaussian_ply(path, means, np.full((n, 3), 0.05), np.tile([1.0, 0, 0, 0], (n, 1)), np.full(n, 0.95),
                          np.tile([0.9, 0.2, 0.1], (n, 1)))  # fmt: skip


def test_cycles_render_covers_object_pixels(tmp_path, ext_zip, rng):
    from PIL import Image

    src = tmp_path / "blob.ply"
    _blob_gaussians(src, rng)
    png = tmp_path / "render.png"
    out = run_check(tmp_path, "render", ext_zip, src, png)
    uv = np.array(json.loads(out.split("UV_JSON ", 1)[1].splitlines()[0]))
    img = np.asarray(Image.open(png).convert("RGBA"), dtype=np.float64) / 255.0
    h, w = img.shape[:2]
    # expected mask: pixels containing projected Gaussian centres (Blender view coords: origin bottom-left)
    cols = np.clip((uv[:, 0] * w).astype(int), 0, w - 1)
    rows = np.clip(((1 - uv[:, 1]) * h).astype(int), 0, h - 1)
    expected = np.zeros((h, w), bool)
    expected[rows, cols] = True
    alpha = img[..., 3]
    assert expected.sum() > 50
    assert (alpha[expected] > 0.5).mean() > 0.9, "object pixels not covered"
    far = np.ones((h, w), bool)
    r0, r1, c0, c1 = rows.min(), rows.max(), cols.min(), cols.max()
    far[max(r0 - 3, 0) : r1 + 4, max(c0 - 3, 0) : c1 + 4] = False
    assert alpha[far].mean() < 0.05, "splats leak far outside the object"
    covered = img[expected & (alpha > 0.5)][:, :3]
    assert covered[:, 0].mean() > covered[:, 1].mean() + 0.3, "colour lost (expected red-ish)"


def _synthetic_reconstruction(out_dir: Path, rng: np.random.Generator) -> None:
    """gaussians.ply / mesh.ply / cameras.json as the model writes them (world = first camera's OpenCV frame)."""
    import trimesh

    out_dir.mkdir(parents=True, exist_ok=True)
    centre_cv = np.array([0.0, 0.0, 2.0])  # object 2 units in front of the first camera
    n = 400
    means = centre_cv + rng.normal(size=(n, 3)) * 0.2
    gp.write_gaussian_ply(out_dir / "gaussians.ply", means, np.full((n, 3), 0.02), np.tile([1.0, 0, 0, 0], (n, 1)),
                          np.full(n, 0.8), rng.uniform(size=(n, 3)))  # fmt: skip
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    mesh.apply_translation(centre_cv)
    mesh.visual.vertex_colors = (rng.uniform(size=(len(mesh.vertices), 4)) * 255).astype(np.uint8)
    mesh.export(out_dir / "mesh.ply")
    views = []
    for i, (yaw, w, h, cx_off) in enumerate([(0.0, 64, 48, 0.0), (0.5, 64, 64, 3.0), (-0.6, 48, 64, -2.5)]):
        eye = centre_cv + 2.0 * np.array([np.sin(yaw), 0.0, -np.cos(yaw)])
        world_from_cam = frames.look_at_world_from_cam_cv(eye, centre_cv, up_world=(0.0, -1.0, 0.0))
        K = np.array([[50.0 + 5 * i, 0, w / 2 + cx_off], [0, 50.0 + 5 * i, h / 2 - cx_off], [0, 0, 1]])
        views.append({"K": K.tolist(), "world_from_cam": world_from_cam.tolist(), "width": w, "height": h})
    (out_dir / "cameras.json").write_text(json.dumps({"views": views}))


def test_reconstruction_folder_import_lines_up(tmp_path, ext_zip, rng):
    good, bad = tmp_path / "recon", tmp_path / "bad"
    _synthetic_reconstruction(good, rng)
    shutil.copytree(good, bad)
    (bad / "cameras.json").write_text('{"views": [{"K": [[1, 0]], "world_from_cam": [], "width": 4, "height": 4}]}')
    out = run_check(tmp_path, "reconstruction_import", ext_zip, good, bad)
    assert "RECON_IMPORT_OK" in out


def test_reconstruct_operator_failures_reported(tmp_path, ext_zip):
    from PIL import Image

    img = tmp_path / "view.png"
    Image.new("RGB", (16, 16), (128, 64, 32)).save(img)
    no_torch = shutil.which("python3", path="/usr/bin") or ""
    if not no_torch or subprocess.run([no_torch, "-c", "import torch"], capture_output=True).returncode == 0:
        pytest.skip("no system python3 without torch to stand in for a broken external Python")
    out = run_check(tmp_path, "reconstruct_failures", ext_zip, img, no_torch)
    assert "FAILURES_OK" in out


@pytest.mark.slow
def test_reconstruct_operator_end_to_end(tmp_path, ext_zip):
    if importlib.util.find_spec("torch") is None:
        pytest.skip("torch not installed")
    try:
        importlib.import_module("polysense.model.reconstruction.reconstruct")
    except ImportError as exc:
        pytest.skip(f"polysense.model.reconstruction.reconstruct not importable yet: {exc}")
    checkpoint = _checkpoint(tmp_path)
    images = _render_input_views(tmp_path)
    out = run_check(tmp_path, "reconstruct_e2e", ext_zip, tmp_path / "recon", checkpoint, sys.executable, *images,
                    timeout=900)  # fmt: skip
    stats = json.loads(out.split("E2E_JSON ", 1)[1].splitlines()[0])
    assert [s["mode"] for s in stats] == ["in_process", "external", "in_process_known_poses"]
    # known poses place every view; pose-free only the reference view (cameras.json placed_views)
    assert [s["cameras"] for s in stats] == [1, 1, len(images)]


@pytest.mark.slow
def test_model_worker_lives_between_clicks_and_not_after(tmp_path, ext_zip):
    """Counted from inside Blender: one worker for two clicks, none after disable, none after quit."""
    require("torch")
    images = _render_input_views(tmp_path)
    out = run_check(tmp_path, "worker_lifecycle", ext_zip, tmp_path / "recon", _checkpoint(tmp_path), sys.executable,
                    *images, timeout=900)  # fmt: skip
    info = json.loads(out.split("WORKER_JSON ", 1)[1].splitlines()[0])
    (pid,) = info["pid_at_quit"]
    assert not Path(f"/proc/{pid}").exists() or "Z" in Path(f"/proc/{pid}/stat").read_text().split()[2], (
        f"worker {pid} still running after Blender quit"
    )


def _checkpoint(tmp_path: Path) -> Path:
    """The trained default checkpoint when present, else a seeded untrained one (exercises the plumbing)."""
    import torch

    from polysense.model import checkpoint as ckpt
    from polysense.model.network import ModelConfig, ReconNet

    if ckpt.DEFAULT_CHECKPOINT.is_file():
        return ckpt.DEFAULT_CHECKPOINT
    torch.manual_seed(0)
    return ckpt.save_model(tmp_path / "untrained.safetensors", ReconNet(ModelConfig(dim=48, heads=2, depth=1)))


def _render_input_views(tmp_path: Path) -> list[Path]:
    """Two tiny Cycles renders of a coloured object (the model's input)."""
    script = tmp_path / "render_inputs.py"
    script.write_text(RENDER_INPUTS)
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / "render_user")}
    proc = subprocess.run(
        [sys.executable, str(script), str(tmp_path)], env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return sorted(tmp_path.glob("input_*.png"))


RENDER_INPUTS = r"""
import math, sys
import bpy
out = sys.argv[1]
bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
bpy.ops.mesh.primitive_monkey_add(size=1.0)
obj = bpy.context.active_object
mat = bpy.data.materials.new("m"); mat.use_nodes = True
mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.8, 0.3, 0.1, 1)
obj.data.materials.append(mat)
light = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN")); scene.collection.objects.link(light)
light.rotation_euler = (0.6, 0.2, 0.3)
cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam")); scene.collection.objects.link(cam)
scene.camera = cam
world = bpy.data.worlds.new("w"); scene.world = world; world.use_nodes = True
world.node_tree.nodes["Background"].inputs["Color"].default_value = (1, 1, 1, 1)
scene.render.engine = "CYCLES"; scene.cycles.samples = 8; scene.cycles.device = "CPU"
scene.render.resolution_x = scene.render.resolution_y = 64
scene.view_settings.view_transform = "Standard"
frames = []
for i, az in enumerate((0.0, 0.6)):
    cam.location = (2.5 * math.sin(az), -2.5 * math.cos(az), 0.6)
    cam.rotation_euler = (math.radians(80), 0, az)
    scene.render.filepath = f"{out}/input_{i}.png"
    bpy.ops.render.render(write_still=True)
    bpy.context.view_layer.update()
    frames.append({"file_path": f"input_{i}.png", "transform_matrix": [list(r) for r in cam.matrix_world]})
import json
with open(f"{out}/transforms.json", "w") as f:  # Blender cameras are OpenGL camera-to-world, as nerfstudio's
    json.dump({"frames": frames}, f)
"""


def test_readme_figure_script_renders(tmp_path, rng):
    require("bpy")
    from PIL import Image

    recon = tmp_path / "recon"
    _synthetic_reconstruction(recon, rng)
    png = tmp_path / "fig.png"
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / "user")}
    proc = subprocess.run([sys.executable, "-m", "polysense.demo.render_readme_figure", str(recon), "--out", str(png),
                           "--size", "32", "--samples", "2"], env=env, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    img = np.asarray(Image.open(png).convert("RGB"), dtype=np.float64) / 255.0
    assert img.shape == (32, 64, 3)
    for panel in (img[:, :32], img[:, 32:]):  # Gaussians | mesh: each differs from the flat background
        assert (np.abs(panel - np.median(panel.reshape(-1, 3), 0)).sum(-1) > 0.1).sum() > 5
