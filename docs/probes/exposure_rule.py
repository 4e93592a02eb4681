"""Exposure candidates on untextured real meshes and procedural objects -> docs/exposure.md, docs/exposure.png.

.venv/bin/python docs/probes/exposure_rule.py [assets dir, default ../shared/assets] [--res 64] [--views 4]
    [--samples 16] [--seeds 3] [--procedural 12]

Every object is rendered by the Cycles sensor as the pipeline does (cameras and light rig from
``rng_for(seed, uid, ...)``), at the rig as sampled ("fixed" exposure, linear EXR kept). The candidates:

* ``standard``   the rig as sampled, Standard view transform (the generator before the rule);
* ``agx`` / ``filmic``   the same linear image through Blender's AgX / Filmic view transform (``bpy``
  ``Image.save_render``);
* ``grey G``    files without a material get base colour G (linear) instead of 0.8: rendered again;
* ``albedo``    every light scaled by min(1, 0.18 / the object's mean albedo luminance) (exact on the linear
  image: Cycles is linear in emitted power);
* ``highlight_cap``   the shipped rule: the Cycles sensor with its default ``exposure="highlight_cap"``,
  rendered again (same seed, so the same noise).

Per view: the clipped fraction (mask pixels at >= 0.95 in all channels of the 8-bit sRGB PNG), the mean
foreground value (sRGB, channels averaged) and the standard deviation of the foreground luma (sRGB; the
shading left). Tables give the worst view and the mean over views.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from polysense.core import exr_io
from polysense.core.cameras import CameraConfig, sample_cameras
from polysense.core.seeding import rng_for
from polysense.generator import cycles_render, exposure
from polysense.generator.asset import ObjectAsset
from polysense.generator.lights import LightConfig, sample_light_rig
from polysense.generator.procedural import make_procedural_asset, procedural_uids
from polysense.generator.sensor_api import SensorContext
from polysense.generator.sources import load_file_asset

REPO = Path(__file__).resolve().parents[2]
#: (label, file, up axis, copy without companions): untextured real meshes; fuze.obj loses its MTL.
REAL = (
    ("bunny.ply", "bunny.ply", "Y", False),
    ("rabbit.obj", "rabbit.obj", "auto", False),
    ("teapot.stl", "teapot.stl", "auto", False),
    ("monkey.glb", "monkey.glb", "auto", False),
    ("fuze.obj (no mtl)", "fuze.obj", "auto", True),
)
GREYS = (0.18, 0.35)
ALBEDO_REF = 0.18
LUMA = np.array([0.2126, 0.7152, 0.0722])


def mean_albedo_luminance(asset: ObjectAsset) -> float:
    """Area-weighted luminance of base colour x mean texture x mean vertex colour (all linear)."""
    num = den = 0.0
    for p in asset.parts:
        tri = p.vertices_world[p.faces]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
        c = np.asarray(p.material.base_color_rgb, dtype=np.float64)
        if p.material.texture_rgb is not None:
            c = c * exposure.srgb_to_linear(p.material.texture_rgb.reshape(-1, 3) / 255.0).mean(0)
        if p.vertex_colors_rgb is not None:
            c = c * np.asarray(p.vertex_colors_rgb).mean(0)
        num += area * float(c @ LUMA)
        den += area
    return num / max(den, 1e-12)


def material_less(asset: ObjectAsset) -> bool:
    """A file part with the loader's default material (untextured, base colour 0.8)."""
    return any(p.material.texture_rgb is None and p.material.base_color_rgb == (0.8, 0.8, 0.8) for p in asset.parts)


def with_grey(asset: ObjectAsset, g: float) -> ObjectAsset:
    parts = tuple(
        dataclasses.replace(p, material=dataclasses.replace(p.material, base_color_rgb=(g, g, g)))
        if p.material.texture_rgb is None and p.material.base_color_rgb == (0.8, 0.8, 0.8)
        else p
        for p in asset.parts
    )
    return dataclasses.replace(asset, parts=parts)


def view_stats(rgb_u8: np.ndarray, fg: np.ndarray) -> tuple[float, float, float]:
    """(clipped fraction, mean foreground value, std of foreground luma), sRGB values in [0, 1]."""
    v = rgb_u8[..., :3][fg].astype(np.float64) / 255.0
    return exposure.clipped_fraction(rgb_u8, fg), float(v.mean()), float((v @ LUMA).std())


def render(ctx: SensorContext, args, mode: str):
    """Cycles RGB + mask of ``ctx``; returns (rgb uint8 [H,W,4] per view, fg [H,W] per view, linear [H,W,4] per view)."""
    from PIL import Image

    shutil.rmtree(ctx.out_dir, ignore_errors=True)
    Path(ctx.out_dir).mkdir(parents=True)
    cfg = cycles_render.CyclesConfig(samples=args.samples, threads=1, write_linear_exr=True, exposure=mode)
    res = cycles_render.render(ctx, cfg, frozenset({"rgb", "mask"}))
    out = Path(ctx.out_dir)
    rgbs, fgs, lins = [], [], []
    for i in range(len(ctx.cameras)):
        f = res.view_files[i]
        rgbs.append(np.asarray(Image.open(out / f["rgb"]).convert("RGBA")))
        fgs.append(np.asarray(Image.open(out / f["mask"])) > 127)
        lins.append(exr_io.read_rgb_exr(out / f["rgb_linear"]))
    return rgbs, fgs, lins, res.meta["exposure_scale"]


def view_transform_png(linear_premult: np.ndarray, transform: str, tmp: Path) -> np.ndarray:
    """Blender's ``transform`` (AgX, Filmic) of straight linear RGB -> uint8 [H,W,3] (what a PNG render saves)."""
    import bpy
    from PIL import Image

    lin = np.asarray(linear_premult, dtype=np.float64)
    alpha = lin[..., 3:4]
    straight = np.where(alpha > 1e-6, lin[..., :3] / np.maximum(alpha, 1e-6), 0.0)
    rgba = np.concatenate([straight, np.ones(straight.shape[:2] + (1,))], -1).astype(np.float32)
    src, dst = tmp / "vt_in.exr", tmp / "vt_out.png"
    exr_io.write_rgb_exr(src, rgba)
    scene = bpy.context.scene
    vs = scene.view_settings
    vs.view_transform, vs.look, vs.exposure, vs.gamma = transform, "None", 0.0, 1.0
    im_settings = scene.render.image_settings
    if hasattr(im_settings, "media_type"):
        im_settings.media_type = "IMAGE"
    im_settings.file_format, im_settings.color_mode, im_settings.color_depth = "PNG", "RGB", "8"
    img = bpy.data.images.load(str(src))
    try:
        img.save_render(str(dst), scene=scene)
    finally:
        bpy.data.images.remove(img)
    return np.asarray(Image.open(dst).convert("RGB"))


def standard_png(linear_premult: np.ndarray, scale: float = 1.0) -> np.ndarray:
    rgba = np.array(linear_premult, dtype=np.float64)
    rgba[..., :3] *= scale
    return cycles_render.premultiplied_to_png_rgba(rgba)


def measure(label: str, asset: ObjectAsset, seed: int, args, tmp: Path, real: bool) -> dict:
    cams = tuple(
        sample_cameras(
            CameraConfig(views=args.views, width=args.res, height=args.res), rng_for(seed, asset.uid, "cameras")
        )
    )
    rig = sample_light_rig(LightConfig(), rng_for(seed, asset.uid, "lights"))
    ctx = SensorContext(asset, cams, rig, tmp / "obj", dataset_seed=seed)
    rgbs, fgs, lins, _ = render(ctx, args, "fixed")
    k_albedo = min(1.0, ALBEDO_REF / max(mean_albedo_luminance(asset), 1e-6))
    pngs: dict[str, list[np.ndarray]] = {
        "standard": [r[..., :3] for r in rgbs],
        "agx": [view_transform_png(lin, "AgX", tmp) for lin in lins],
        "filmic": [view_transform_png(lin, "Filmic", tmp) for lin in lins],
        "albedo": [standard_png(lin, k_albedo)[..., :3] for lin in lins],
    }
    cap_rgbs, cap_fgs, _, k_cap = render(ctx, args, "highlight_cap")
    assert all((a == b).all() for a, b in zip(cap_fgs, fgs)), "the mask must not depend on the exposure"
    pngs["highlight_cap"] = [r[..., :3] for r in cap_rgbs]
    if k_cap == 1.0:  # the rule's extra passes must leave the image alone
        assert all((a == b).all() for a, b in zip(cap_rgbs, rgbs)), f"{label}: k = 1 but the RGB changed"
    if real:
        for g in GREYS:
            grey_rgbs, _, _, _ = render(dataclasses.replace(ctx, asset=with_grey(asset, g)), args, "fixed")
            pngs[f"grey {g}"] = [r[..., :3] for r in grey_rgbs]
    stats = {name: [view_stats(im, fg) for im, fg in zip(ims, fgs)] for name, ims in pngs.items()}
    return {
        "label": label,
        "uid": asset.uid,
        "categories": ",".join(asset.categories),
        "seed": seed,
        "stats": stats,
        "pngs": pngs,
        "alpha": [r[..., 3] for r in rgbs],
        "k_cap": k_cap,
        "k_albedo": k_albedo,
        "material_less": material_less(asset),
    }


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def table(rows: list[dict], candidates: list[str], metric: int, fmt, worst: bool) -> list[str]:
    """One markdown table: a row per label, a column per candidate; worst (max) or mean over views."""
    labels = list(dict.fromkeys(r["label"] for r in rows))
    out = ["| object | " + " | ".join(candidates) + " |", "|---|" + "---|" * len(candidates)]
    for lab in labels:
        cells = []
        for c in candidates:
            vals = [s[metric] for r in rows if r["label"] == lab and c in r["stats"] for s in r["stats"][c]]
            cells.append(fmt(max(vals) if worst else float(np.mean(vals))) if vals else "–")
        out.append(f"| {lab} | " + " | ".join(cells) + " |")
    return out


def figure(rows: list[dict], candidates: list[str], path: Path) -> None:
    """One view per real mesh (first seed, view 0), a column per candidate, over mid grey."""
    from PIL import Image, ImageDraw

    picks = [r for r in rows if r["seed"] == 0]
    size = picks[0]["pngs"]["standard"][0].shape[0]
    cell, pad, head = size * 2, 4, 14
    w, h = pad + len(candidates) * (cell + pad), head + len(picks) * (cell + pad)
    canvas = Image.new("RGB", (w + 110, h), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    for j, c in enumerate(candidates):
        draw.text((110 + pad + j * (cell + pad), 2), c, fill=(0, 0, 0))
    for i, r in enumerate(picks):
        y = head + i * (cell + pad)
        draw.text((2, y + cell // 2), r["label"], fill=(0, 0, 0))
        a = r["alpha"][0][..., None].astype(np.float64) / 255.0
        for j, c in enumerate(candidates):
            im = r["pngs"][c][0].astype(np.float64)
            comp = np.clip(im * a + 128.0 * (1 - a) + 0.5, 0, 255).astype(np.uint8)
            tile = Image.fromarray(comp).resize((cell, cell), Image.NEAREST)
            canvas.paste(tile, (110 + pad + j * (cell + pad), y))
    canvas.save(path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("assets", nargs="?", default=str(REPO.parent / "shared" / "assets"))
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--procedural", type=int, default=18)
    ap.add_argument("--out", default=str(REPO / "docs" / "exposure.md"))
    ap.add_argument("--label", default="", help="the code measured (default: git describe --always --dirty)")
    args = ap.parse_args(argv)
    assets_dir = Path(args.assets)
    t0 = time.perf_counter()
    real_rows, proc_rows = [], []
    with tempfile.TemporaryDirectory(prefix="exposure_") as tmp_s:
        tmp = Path(tmp_s)
        for label, name, up, alone in REAL:
            src = assets_dir / name
            if alone:  # the mesh without its companion files (MTL, textures)
                (tmp / "alone").mkdir(exist_ok=True)
                src = Path(shutil.copy(src, tmp / "alone" / name))
            asset = load_file_asset(src, up_axis=up)
            for seed in range(args.seeds):
                real_rows.append(measure(label, asset, seed, args, tmp, real=True))
                print(f"{label} seed {seed}: k_cap {real_rows[-1]['k_cap']:.3f}", file=sys.stderr)
        for uid in procedural_uids(args.procedural):
            proc_rows.append(measure(uid, make_procedural_asset(uid, 0), 0, args, tmp, real=False))
            print(f"{uid}: k_cap {proc_rows[-1]['k_cap']:.3f}", file=sys.stderr)
    seconds = time.perf_counter() - t0
    if not args.label:
        git = ["git", "describe", "--always", "--dirty"]
        args.label = subprocess.run(git, capture_output=True, text=True, cwd=REPO).stdout.strip() or "?"
    write_doc(Path(args.out), real_rows, proc_rows, args, seconds)
    return 0


def write_doc(out: Path, real_rows, proc_rows, args, seconds: float) -> None:
    real_c = ["standard", *[f"grey {g}" for g in GREYS], "albedo", "agx", "filmic", "highlight_cap"]
    proc_c = ["standard", "albedo", "agx", "filmic", "highlight_cap"]
    png = out.with_suffix(".png")
    figure(real_rows, ["standard", f"grey {GREYS[0]}", "agx", "highlight_cap"], png)
    target = cycles_render.CyclesConfig().max_clipped_fraction
    warn = exposure.WARN_CLIPPED_FRACTION

    def pooled(rows, c, m, fn):
        return fn([s[m] for r in rows for s in r["stats"][c]])

    less = [r for r in real_rows if r["material_less"]]
    less_names = ", ".join(dict.fromkeys(r["label"] for r in less))
    worst = {c: pooled(less, c, 0, max) for c in real_c}
    std = {c: pooled(less, c, 2, np.mean) for c in real_c}
    under = [c for c in real_c if worst[c] < warn]
    best = max(under, key=lambda c: std[c]) if under else None
    changed = {
        c: sum(any((a != b).any() for a, b in zip(r["pngs"][c], r["pngs"]["standard"])) for r in proc_rows)
        for c in proc_c
    }
    k_real = [r["k_cap"] for r in less]
    proc_warned = [r for r in proc_rows if max(s[0] for s in r["stats"]["highlight_cap"]) > warn]
    lines = [
        "# Exposure: keeping the shading of bright objects",
        "",
        f"Generated by `docs/probes/exposure_rule.py` at {args.label} ({args.res} px, "
        f"{args.views} views, {args.samples} spp, {args.seeds} light rigs per real mesh, {args.procedural} "
        f"procedural objects; {seconds:.0f} s on the shared 2-core machine). Rerun it to regenerate every number "
        "and the picture.",
        "",
        "## The rule",
        "",
        "A foreground pixel is **clipped** when its 8-bit sRGB value is >= 0.95 in all three channels (white, no",
        "shading left). The Cycles sensor (`--cycles.exposure highlight_cap`, the default) renders every view of",
        "an object under the sampled light rig, then multiplies the object's linear radiance by one factor",
        "",
        "    k = min(1, min over views of the largest factor that leaves at most --cycles.max-clipped-fraction",
        f"           ({100 * target:.0f} %) of the view's foreground clipped among its diffuse-lit pixels)",
        "",
        "and encodes with the Standard view transform (sRGB OETF) as before. *Diffuse-lit*: at least half of",
        "the pixel's luminance comes from Cycles' diffuse passes; a mirror image of a light in metal, glass or a",
        "glossy coat is meant to be white, and counting it would darken a metal object to black. One factor for",
        "all views keeps the views photometrically consistent. Cycles is linear in emitted power, so this is the",
        "same as scaling every light and the ambient by k: `meta.json` records the scaled rig under `lights` and",
        "k under `exposure.scale`, and polarization renders under the scaled rig. An object with k = 1 renders",
        "byte for byte as before. `meta.json` records `exposure.clipped_fraction` per view (mask pixels of the",
        f"PNG as written); `polysense generate` prints a warning naming object and view when a view exceeds "
        f"{100 * warn:.0f} %. `--cycles.exposure fixed` renders the rig as sampled (the look before the rule).",
        "",
        "**This changes the training data's look** for bright objects; data generated before and after the rule",
        f"differ for every object with k < 1: here {sum(k < 1 for k in k_real)} of {len(k_real)} renders of the",
        f"material-less meshes (k {min(k_real):.2f}–{max(k_real):.2f}) and {changed['highlight_cap']} of "
        f"{len(proc_rows)} procedural objects.",
        "",
        "## Choice",
        "",
        f"Candidates keeping every view of the material-less meshes ({less_names}) under {100 * warn:.0f} %: "
        + (", ".join(f"`{c}` (worst view {_pct(worst[c])} %)" for c in under) or "none")
        + "."
        + (
            f" Of these, `{best}` keeps the most shading (foreground luma std {std[best]:.3f}; `standard` "
            f"{std['standard']:.3f}" + "".join(f", `{c}` {std[c]:.3f}" for c in under if c != best) + ")."
            if best
            else ""
        ),
        "Procedural objects whose PNGs change: "
        + ", ".join(f"`{c}` {changed[c]} of {len(proc_rows)}" for c in proc_c if c != "standard")
        + f". A fixed grey albedo is one exposure for every rig: grey {GREYS[0]} still clips "
        f"{_pct(worst[f'grey {GREYS[0]}'])} % in the worst view, and the brightest rig here needs k = "
        f"{min(k_real):.2f} on the 0.8 default albedo (an effective albedo of {0.8 * min(k_real):.2f}), which a "
        "fixed grey would impose on the dim rigs too. AgX and Filmic are a new tone curve for every image.",
        "",
        "## Candidates on untextured real meshes",
        "",
        "`standard` is the generator before the rule. `grey G`: files without a material get linear base",
        f"colour G instead of 0.8. `albedo`: every light times min(1, {ALBEDO_REF} / mean albedo luminance).",
        "`agx` / `filmic`: Blender's view transforms on the same linear image. `highlight_cap`: the rule.",
        "fuze.obj without its MTL gets trimesh's default material (dark grey, textured), so it is not",
        "material-less for `grey G`; it is a dark object (the rule's k there is "
        + ", ".join(f"{r['k_cap']:.2f}" for r in real_rows if not r["material_less"])
        + ") whose clipped pixels are highlights that are not diffuse-lit: the rule does not count them, so its",
        "worst view stays where it was.",
        "",
        "Worst view, clipped foreground (%):",
        "",
        *table(real_rows, real_c, 0, _pct, worst=True),
        "",
        "Mean over views, clipped foreground (%):",
        "",
        *table(real_rows, real_c, 0, _pct, worst=False),
        "",
        "Mean foreground value (sRGB, 0–1):",
        "",
        *table(real_rows, real_c, 1, lambda x: f"{x:.2f}", worst=False),
        "",
        "Shading left: standard deviation of the foreground luma (sRGB), mean over views:",
        "",
        *table(real_rows, real_c, 2, lambda x: f"{x:.3f}", worst=False),
        "",
        f"Pooled over the material-less meshes ({less_names}):",
        "",
        "| candidate | worst view clipped (%) | mean clipped (%) | mean value | luma std |",
        "|---|---|---|---|---|",
        *[
            f"| {c} | {_pct(worst[c])} | {_pct(pooled(less, c, 0, np.mean))} | "
            f"{pooled(less, c, 1, np.mean):.2f} | {std[c]:.3f} |"
            for c in real_c
        ],
        "",
        f"![first rig, view 0 of each mesh: standard, grey {GREYS[0]}, agx, highlight_cap]({png.name})",
        "",
        f"*First rig, view 0 of each mesh, over mid grey: standard, grey {GREYS[0]}, agx, highlight_cap.*",
        "",
        "## Procedural objects",
        "",
        "| candidate | worst view clipped (%) | mean clipped (%) | mean value | luma std |",
        "|---|---|---|---|---|",
        *[
            f"| {c} | {_pct(pooled(proc_rows, c, 0, max))} | {_pct(pooled(proc_rows, c, 0, np.mean))} | "
            f"{pooled(proc_rows, c, 1, np.mean):.2f} | {pooled(proc_rows, c, 2, np.mean):.3f} |"
            for c in proc_c
        ],
        "",
        "Per object, before (`standard`) -> after (`highlight_cap`):",
        "",
        "| object | materials | k | worst view clipped (%) | mean value |",
        "|---|---|---|---|---|",
        *[
            f"| {r['uid']} | {r['categories']} | {r['k_cap']:.3f} | "
            f"{_pct(max(s[0] for s in r['stats']['standard']))} -> "
            f"{_pct(max(s[0] for s in r['stats']['highlight_cap']))} | "
            f"{np.mean([s[1] for s in r['stats']['standard']]):.2f} -> "
            f"{np.mean([s[1] for s in r['stats']['highlight_cap']]):.2f} |"
            for r in proc_rows
        ],
        "",
        f"{len(proc_warned)} of {len(proc_rows)} procedural objects keep a view over {100 * warn:.0f} % and get "
        "the run-summary warning: "
        + (", ".join(f"{r['uid']} ({r['categories']})" for r in proc_warned) or "none")
        + (
            ". Each has metal, glass or glossy parts, whose highlights the rule does not count (they are meant to"
            " be white); the warning names those materials."
            if all(set(r["categories"].split(",")) & {"metal", "glass", "glossy_plastic"} for r in proc_warned)
            else "."
        ),
        "",
    ]
    out.write_text("\n".join(lines))
    print(f"wrote {out} and {png}")


if __name__ == "__main__":
    raise SystemExit(main())
