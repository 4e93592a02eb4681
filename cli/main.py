"""The ``polysense`` command: ``generate``, ``bench``, ``train``, ``reconstruct``, ``eval``, ``compare``.

Each subcommand lives in its own module and is imported only when used, so ``polysense generate`` never
loads torch and ``polysense reconstruct`` never loads Blender.
"""

from __future__ import annotations

import importlib
import sys

SUBCOMMANDS = {
    "generate": ("polysense.cli.generate", "generate a synthetic multi-sensor dataset"),
    "bench": ("polysense.cli.bench", "run a benchmark: generator | polarization | lidar | model | ... | ray | scale"),
    "train": ("polysense.model.training.train", "train the reconstruction model"),
    "train-pose": ("polysense.model.training.train_orbit_pose", "train the orbit-pose network (relative view pose)"),
    "reconstruct": ("polysense.cli.reconstruct", "images -> gaussians.ply, mesh, cameras"),
    "eval": ("polysense.model.evaluation.evaluate", "evaluate a checkpoint on a dataset"),
    "eval-pose": ("polysense.model.evaluation.orbit_pose_eval", "relative-pose accuracy of an orbit-pose checkpoint"),
    "compare": ("polysense.cli.compare", "polysense against baselines: strict scores, time, stability"),
}


def _usage() -> str:
    lines = ["usage: polysense <command> [options]   (polysense <command> --help for its options)", "", "commands:"]
    lines += [f"  {name:<12} {desc}" for name, (_, desc) in SUBCOMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"polysense: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(SUBCOMMANDS[name][0])
    return int(module.cli_main(rest) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
