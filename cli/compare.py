"""``polysense compare``: the CLI generated from :class:`~polysense.model.evaluation.compare.CompareConfig`.

    polysense compare --dataset D [--methods ...] [--views 1 2 4 8] --out DIR
    polysense compare --suite stability [--quick] --out DIR

The comparison is :func:`polysense.model.evaluation.compare.run_compare`; with ``--suite stability`` the suite's
datasets are generated first (:mod:`polysense.cli.stability_data`, reused when already there), then
:func:`polysense.model.evaluation.stability.run_stability` runs on them.
"""

from __future__ import annotations

import sys
from pathlib import Path

from polysense.model.evaluation.compare import CompareConfig


def cli_main(argv: list[str] | None = None) -> int:
    import tyro

    from polysense.model.evaluation import compare

    cfg = tyro.cli(CompareConfig, args=argv, prog="polysense compare", description=compare.__doc__.splitlines()[0])
    try:
        if cfg.suite == "stability":
            from polysense.cli.stability_data import ensure_sources
            from polysense.model.evaluation.stability import objects_per_condition, run_stability

            paths, gen_s = ensure_sources(Path(cfg.suite_data), objects_per_condition(cfg))
            run_stability(cfg, paths, gen_s)
            print((Path(cfg.out) / "stability.md").read_text())
        else:
            compare.run_compare(cfg)
            print((Path(cfg.out) / "compare.md").read_text())
    except ValueError as exc:
        print(f"polysense compare: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(cli_main())
