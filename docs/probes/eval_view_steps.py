"""Probe: how large is a step between view counts against the noise of the object sample?

Reads one or more ``polysense eval`` outputs and prints, per step (1 -> 2, 2 -> 4, 4 -> 8 views, and 1 -> 8), the mean change
of the merged F@0.05 over objects, the standard deviation of the per-object changes, the standard error of the
mean change and the number of objects that gain. With a second file, also the per-object change between the two
runs at each view count. With ``--pool``, the files are evaluations of different objects (e.g. two held-out
splits) and are read as one sample. ``--by-family`` adds the mean F@0.05 per procedural family and view count of
every file. ``--strict`` reads the strict score (``merged_strict``: no ICP) instead of the ICP-aligned one.

    python docs/probes/eval_view_steps.py docs/eval/eval.json [out/base_test/eval.json]
    python docs/probes/eval_view_steps.py --pool docs/eval/eval.json docs/eval_test2/eval.json
    python docs/probes/eval_view_steps.py --by-family docs/eval_test2/eval.json docs/eval_test2_first/eval.json
"""

from __future__ import annotations

import json
import sys

import numpy as np


def per_object(path: str, key: str = "fscore@0.05", output: str = "merged") -> dict[str, dict[int, float]]:
    out: dict[str, dict[int, float]] = {}
    for r in json.load(open(path))["records"]:
        out.setdefault(r["uid"], {})[r["views"]] = (r.get(output) or {}).get(key, 0.0)
    return out


def main() -> None:
    args = sys.argv[1:]
    pool, by_family, strict = "--pool" in args, "--by-family" in args, "--strict" in args
    paths = [p for p in args if p not in ("--pool", "--by-family", "--strict")]
    output = "merged_strict" if strict else "merged"
    if by_family:
        for p in paths:
            print(f"{p}: {output} F@0.05 per family at 1 / 2 / 4 / 8 views")
            fam: dict[str, dict[int, list[float]]] = {}
            for r in json.load(open(p))["records"]:
                fam.setdefault(r["family"], {}).setdefault(r["views"], []).append(
                    (r.get(output) or {}).get("fscore@0.05", 0.0)
                )
            for f in sorted(fam):
                print(
                    f"  {f:10s} "
                    + " / ".join(f"{np.mean(fam[f][v]):.3f}" for v in (1, 2, 4, 8))
                    + f"  ({len(fam[f][1])} objects)"
                )
        return
    runs = [per_object(p, output=output) for p in paths]
    if pool:  # one sample: keys (file, uid), since uids repeat across splits
        runs = [{(p, u): v for p, r in zip(paths, runs) for u, v in r.items()}]
    a = runs[0]
    print(f"{' + '.join(paths) if pool else paths[0]}: {len(a)} objects, {output} F@0.05")
    means = {v: np.mean([a[u][v] for u in a]) for v in (1, 2, 4, 8)}
    print("  mean at 1 / 2 / 4 / 8 views: " + " / ".join(f"{means[v]:.3f}" for v in (1, 2, 4, 8)))
    for lo, hi in ((1, 2), (2, 4), (4, 8), (1, 8)):
        d = np.array([a[u][hi] - a[u][lo] for u in a])
        print(
            f"  {lo} -> {hi} views: mean {d.mean():+.4f}, per-object std {d.std():.3f}, standard error "
            f"{d.std() / np.sqrt(len(d)):.4f}, {int((d > 0).sum())} of {len(d)} objects gain"
        )
    if len(runs) > 1:
        b = runs[1]
        for v in (2, 4, 8):
            d = np.array([a[u][v] - b[u][v] for u in a])
            print(f"  {v} views, {paths[0]} - {paths[1]}: mean {d.mean():+.4f}, per-object std {d.std():.3f}")


if __name__ == "__main__":
    main()
