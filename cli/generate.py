"""``polysense generate``: the CLI generated from :class:`GenerateConfig`."""

from __future__ import annotations

import sys

import tyro

from polysense.generator.config import GenerateConfig


def _split_commas(argv: list[str]) -> list[str]:
    """Accept ``--sensors rgb,depth`` as well as tyro's ``--sensors rgb depth``."""
    out: list[str] = []
    for i, a in enumerate(argv):
        if i > 0 and argv[i - 1] in ("--sensors", "--families") and "," in a:
            out += [s for s in a.split(",") if s]
        else:
            out.append(a)
    return out


def cli_main(argv: list[str] | None = None) -> int:
    from polysense.generator import runner

    argv = _split_commas(list(sys.argv[1:] if argv is None else argv))
    try:
        cfg = tyro.cli(GenerateConfig, args=argv, prog="polysense generate")
    except ValueError as exc:
        print(f"polysense generate: {exc}", file=sys.stderr)
        return 2
    summary = runner.run(cfg)
    for w in summary.warnings:
        print(f"polysense generate: warning: {w}", file=sys.stderr)
    print(
        f"polysense generate: {len(summary.done)} objects written, {len(summary.skipped)} already done, "
        f"{len(summary.failed)} failed in {summary.seconds:.1f} s -> {cfg.out} "
        f"(manifest.jsonl lists finished objects; errors.jsonl the failures)"
    )
    return 0 if not summary.failed or summary.done or summary.skipped else 1
