"""``polysense bench <name>``: run one of the repo's benchmark scripts (each writes its table to docs/)."""

from __future__ import annotations

import importlib
import sys

BENCHES = {
    "generator": "polysense.bench.bench_generator",
    "polarization": "polysense.bench.bench_polarization",
    "lidar": "polysense.bench.bench_lidar",
    "model": "polysense.bench.bench_model",
    "merge": "polysense.bench.bench_merge",
    "counts": "polysense.bench.bench_counts",
    "addon": "polysense.bench.bench_addon",
    "ray": "polysense.bench.bench_ray_scaling",
    "scale": "polysense.bench.scale_projection",  # after `generator` and `ray`: it reads their JSON
}


def cli_main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or (argv[0] not in BENCHES and argv[0] != "all"):
        print("usage: polysense bench {" + "|".join([*BENCHES, "all"]) + "} [options]")
        return 0 if not argv or argv[0] in ("-h", "--help") else 2
    names = list(BENCHES) if argv[0] == "all" else [argv[0]]
    for name in names:
        mod = importlib.import_module(BENCHES[name])
        rc = mod.main(argv[1:]) if mod.main.__code__.co_argcount else mod.main()
        if rc:
            return int(rc)
    return 0
