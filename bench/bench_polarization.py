"""Benchmark of the Mitsuba polarization sensor: seconds per view and DoLP noise against samples per pixel.

``python -m polysense.bench.bench_polarization [--quick]`` renders a test object (a glossy plastic
sphere inside a metal torus, built from trimesh primitives) with the llvm and scalar polarized variants at
several sample counts, measures the wall time of one view, and the RMSE of DoLP on the object's pixels
against a high-sample llvm reference. Writes ``docs/bench_polarization.md`` (table) and
``docs/bench_polarization.png`` (time and error against samples).
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from polysense.core import frames
from polysense.core.cameras import Camera
from polysense.generator import mitsuba_render as mr
from polysense.generator import polarization as pol
from polysense.generator.asset import Material, ObjectAsset, Part
from polysense.generator.lights import Light, LightRig


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """What the polarization benchmark measures."""

    size_px: int = 256
    """Square image side."""
    samples: tuple[int, ...] = (4, 16, 64, 256)
    """Sample counts timed and compared with the reference."""
    reference_samples: int = 2048
    """Samples per pixel of the llvm reference DoLP."""
    variants: tuple[str, ...] = (mr.LLVM_SPECTRAL, mr.SCALAR_SPECTRAL)
    out_dir: Path = Path("docs")
    """Where bench_polarization.md / .png go."""
    quick: bool = False
    """128 px, reference at 256 spp: a run of about a minute on two cores."""
    seed: int = 0


def bench_asset() -> ObjectAsset:
    """Glossy red plastic sphere inside a gold-ish metal torus (about 16k triangles)."""
    import trimesh

    sph = trimesh.creation.icosphere(subdivisions=4, radius=0.3)
    tor = trimesh.creation.torus(major_radius=0.38, minor_radius=0.1, major_sections=96, minor_sections=32)
    tilt = trimesh.transformations.rotation_matrix(math.radians(60), [1, 0, 0])
    tor.apply_transform(tilt)
    return ObjectAsset(
        "bench_sphere_torus",
        "bench_polarization",
        (
            Part(
                np.asarray(sph.vertices),
                np.asarray(sph.faces),
                Material("glossy_plastic", (0.7, 0.15, 0.1), 0.15),
                name="sphere",
            ),
            Part(
                np.asarray(tor.vertices), np.asarray(tor.faces), Material("metal", (0.95, 0.8, 0.5), 0.3), name="torus"
            ),
        ),
    )


def bench_camera(size_px: int) -> Camera:
    K = frames.K_from_fov(math.radians(40.0), size_px, size_px)
    return Camera(K, frames.look_at_world_from_cam_cv((1.6, -0.9, 0.7), np.zeros(3)), size_px, size_px)


def bench_lights() -> LightRig:
    return LightRig(
        (
            Light("area", (2.0, -2.0, 3.0), (1, 1, 1), 300.0, 1.0),
            Light("area", (-3.0, -1.0, 0.5), (1, 1, 1), 90.0, 1.5),
            Light("point", (-1.5, 2.5, 2.0), (1, 1, 1), 60.0),
        ),
        (0.2, 0.2, 0.2),
    )


def _dolp_image(
    variant: str, samples: int, seed: int, asset, cam, lights, repeat: bool = True
) -> tuple[np.ndarray, float, float]:
    """(DoLP [H,W], seconds of the first render, seconds of a second render with another seed, or of the
    first when not ``repeat``)."""
    mr.select_variant(variant)
    cfg = mr.PolarizationConfig(samples=samples, variant=variant)
    scene, _ = mr.build_scene(asset, (cam,), lights, cfg)
    t = time.perf_counter()
    s = mr.render_stokes_view(scene, 0, seed)
    first = time.perf_counter() - t
    if not repeat:
        return pol.dolp(pol.stokes_luminance(s)), first, first
    t = time.perf_counter()
    s = mr.render_stokes_view(scene, 0, seed + 1)
    second = time.perf_counter() - t
    return pol.dolp(pol.stokes_luminance(s)), first, second


def run_benchmark(cfg: BenchConfig) -> list[dict]:
    """Rows {variant, samples, seconds_first, seconds_per_view, dolp_rmse}; the reference row has rmse 0."""
    size = 128 if cfg.quick else cfg.size_px
    ref_spp = 256 if cfg.quick else cfg.reference_samples
    asset, cam, lights = bench_asset(), bench_camera(size), bench_lights()
    fg = mr.render_mask(asset, (cam,), mr.PolarizationConfig(variant=cfg.variants[0]))[0]
    ref, ref_first, ref_t = _dolp_image(cfg.variants[0], ref_spp, cfg.seed + 1000, asset, cam, lights, repeat=False)
    rows = [
        {
            "variant": cfg.variants[0],
            "samples": ref_spp,
            "seconds_first": ref_first,
            "seconds_per_view": ref_t,
            "dolp_rmse": 0.0,
            "dolp_mae": 0.0,
            "reference": True,
        }
    ]
    for variant in cfg.variants:
        for spp in cfg.samples:
            d, first, t = _dolp_image(variant, spp, cfg.seed, asset, cam, lights)
            rmse = float(np.sqrt(np.mean((d[fg] - ref[fg]) ** 2)))
            mae = float(np.mean(np.abs(d[fg] - ref[fg])))
            rows.append(
                {
                    "variant": variant,
                    "samples": spp,
                    "seconds_first": first,
                    "seconds_per_view": t,
                    "dolp_rmse": rmse,
                    "dolp_mae": mae,
                    "reference": False,
                }
            )
            print(
                f"{variant:28s} {spp:5d} spp  {t:7.2f} s/view (first {first:6.2f} s)  DoLP RMSE {rmse:.4f} MAE {mae:.4f}"
            )
    for r in rows:
        r["size_px"] = size
        r["triangles"] = int(sum(len(p.faces) for p in asset.parts))
        r["foreground_px"] = int(fg.sum())
        r["mean_reference_dolp"] = float(ref[fg].mean())
    return rows


def write_report(rows: list[dict], out_dir: Path) -> tuple[Path, Path]:
    """docs/bench_polarization.md (table) and .png (two panels: seconds and DoLP RMSE against spp)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    ref = next(r for r in rows if r["reference"])
    meas = [r for r in rows if not r["reference"]]
    size = ref["size_px"]
    fig, (ax_t, ax_e) = plt.subplots(1, 2, figsize=(9, 3.6))
    for variant in dict.fromkeys(r["variant"] for r in meas):
        rs = [r for r in meas if r["variant"] == variant]
        spp = [r["samples"] for r in rs]
        ax_t.plot(spp, [r["seconds_per_view"] for r in rs], "o-", label=variant)
        ax_e.plot(spp, [r["dolp_rmse"] for r in rs], "o-", label=variant)
    spp_all = sorted({r["samples"] for r in meas})
    e0 = meas[0]["dolp_rmse"] * math.sqrt(meas[0]["samples"])
    ax_e.plot(spp_all, [e0 / math.sqrt(s) for s in spp_all], "k:", label="1/sqrt(spp)")
    for ax in (ax_t, ax_e):
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("samples per pixel")
        ax.grid(True, which="both", alpha=0.3)
    ax_t.set_ylabel(f"seconds per view ({size}x{size})")
    ax_e.set_ylabel(f"DoLP RMSE vs {ref['samples']} spp")
    ax_e.legend(fontsize=7)
    fig.suptitle(f"Mitsuba polarization: {ref['triangles']} triangles, {size}px, 2-core CPU", fontsize=9)
    fig.tight_layout()
    png = out_dir / "bench_polarization.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    lines = [
        "# Polarization benchmark (Mitsuba 3 `stokes` integrator)",
        "",
        f"Test object: glossy plastic sphere + metal torus, {ref['triangles']} triangles, one view at {size}x{size} "
        f"({ref['foreground_px']} object pixels), three lights + ambient. DoLP RMSE is over object pixels against "
        f"a {ref['samples']}-spp `{ref['variant']}` render (mean reference DoLP {ref['mean_reference_dolp']:.3f}); the "
        "reference's own noise (about the 1/sqrt curve at its spp) is a floor. Seconds are wall time of one "
        "render after a first one (which includes llvm's kernel compilation in 'first'); the reference is timed "
        "once. The machine is a shared 2-core CPU: timings carry a few tens of percent of contention noise. RMSE "
        "falls slower than 1/sqrt(spp) because rare bright paths (metal reflecting the glossy sphere and the "
        "lights) dominate it; the mean absolute error shows the typical pixel.",
        "",
        "Regenerate: `python -m polysense.bench.bench_polarization` (`--quick` for 128 px).",
        "",
        "| variant | spp | s/view | first render s | DoLP RMSE | DoLP mean abs error |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        tag = " (reference)" if r["reference"] else ""
        lines.append(
            f"| {r['variant']}{tag} | {r['samples']} | {r['seconds_per_view']:.2f} | {r['seconds_first']:.2f} "
            f"| {r['dolp_rmse']:.4f} | {r['dolp_mae']:.4f} |"
        )
    lines += [
        "",
        "![time and DoLP error against samples](bench_polarization.png)",
        "",
        "Conventions of the written files: see `polysense.generator.mitsuba_render` (module docstring) and "
        "`meta.json` -> `sensors.polarization.conventions`.",
        "",
    ]
    md = out_dir / "bench_polarization.md"
    md.write_text("\n".join(lines))
    return md, png


def main(argv: list[str] | None = None) -> None:
    import tyro

    cfg = tyro.cli(BenchConfig, args=argv)
    rows = run_benchmark(cfg)
    md, png = write_report(rows, cfg.out_dir)
    print(f"wrote {md} and {png}")


if __name__ == "__main__":
    main()
