"""Per-object strict F@0.05 of one or more ``polysense eval`` runs, side by side (a markdown table).

    .venv/bin/python docs/probes/eval_per_object.py docs/eval_real/eval_64 docs/eval_real/eval_128 [--views 1 4 8]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", type=Path, nargs="+", help="polysense eval output folders (eval.json)")
    ap.add_argument("--views", type=int, nargs="+", default=[1, 4, 8])
    args = ap.parse_args()
    tables = {}
    for run in args.runs:
        recs = json.loads((run / "eval.json").read_text())["records"]
        tables[run.name] = {(r["uid"], r["views"]): r["merged_strict"]["fscore@0.05"] for r in recs}
    uids = sorted({u for t in tables.values() for u, _ in t})
    cols = [f"{name} {n}v" for name in tables for n in args.views]
    print("| object | " + " | ".join(cols) + " |")
    print("|---|" + "---:|" * len(cols))
    for u in uids:
        cells = [f"{t[(u, n)]:.3f}" if (u, n) in t else "" for t in tables.values() for n in args.views]
        print(f"| {u} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
