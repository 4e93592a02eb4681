"""``make demo``: generate the built-in default dataset, then reconstruct a held-out object with the
shipped checkpoint, and say where everything is."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from polysense.core import dataset_format as fmt
from polysense.generator.config import GenerateConfig, RunConfig


def default_demo_config(out: Path) -> GenerateConfig:
    """A small procedural dataset: one object per family, 8 views at 128², all sensors.

    Seed 1: disjoint from the training set's seed 0, and the ``vase`` family is never trained on."""
    return GenerateConfig(
        out=str(out / "dataset"),
        count=9,
        views=8,
        resolution=128,
        samples=32,
        seed=1,
        sensors=("rgb", "depth", "normal", "mask", "polarization", "lidar", "points"),
        run=RunConfig(workers=1, recycle_every=20, timeout_s=900),
    )


def _describe(root: Path) -> str:
    objs = fmt.list_objects(root)
    errors = fmt.read_jsonl(root / "errors.jsonl")
    lines = [f"dataset: {root}  ({len(objs)} objects, {len(errors)} errors)"]
    if objs:
        cams, files = fmt.read_cameras(objs[0])
        meta = json.loads((objs[0] / "meta.json").read_text())
        lines.append(
            f"  e.g. {objs[0].name}: family {meta['family']}, materials {meta['categories']}, {len(cams)} views"
        )
        lines.append(f"    per view: {', '.join(sorted(files[0]))}")
        lines.append(f"    per object: {', '.join(sorted(meta['files']))}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="out/demo")
    ap.add_argument("--skip-reconstruct", action="store_true")
    args = ap.parse_args(argv)
    out = Path(args.out)
    from polysense.generator import runner

    cfg = default_demo_config(out)
    summary = runner.run(cfg)
    print(f"generated {len(summary.done)} objects ({len(summary.skipped)} already there) in {summary.seconds:.0f} s")
    print(_describe(Path(cfg.out)))
    if not args.skip_reconstruct:
        from polysense.demo.demo_reconstruct import reconstruct_demo

        reconstruct_demo(Path(cfg.out), out / "reconstruction", figure=out / "reconstruction" / "comparison.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
