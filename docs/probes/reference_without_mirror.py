"""Probe: what the reference view's mirror term buys. Runs ``polysense eval`` (its arguments) with the consensus
choice made from the shape distances alone for three or more views (``reference_view.choose_reference`` without
its ``mirror`` argument; with two views the mirror term is all the choice has, so it stays). The mirrored pass
still runs, so timings do not show the saving (about 0.1 s at 4 views: half the single-view network passes).

    python docs/probes/reference_without_mirror.py --dataset data/eval --split all --view-counts 4 8 --out out/nomirror
    python docs/probes/eval_paired.py out/dev_ref/eval.json out/nomirror/eval.json

Measured on data/eval (27 objects, against the shipped choice): strict F@0.05 -0.033 +- 0.014 / -0.009 +- 0.010 and
F@0.02 -0.021 +- 0.010 / -0.005 +- 0.008 at 4 / 8 views, the reference changed on 21 / 15 of 27 objects: the term
pays for its time.
"""

from __future__ import annotations

import sys


def main() -> None:
    import polysense.model.reconstruction.reference_view as rv

    choose = rv.choose_reference

    def without_mirror(distances, foreground_px, mirror=None):
        return choose(distances, foreground_px, mirror if len(foreground_px) <= 2 else None)

    rv.choose_reference = without_mirror
    from polysense.model.evaluation import evaluate

    raise SystemExit(evaluate.cli_main(sys.argv[1:]))


if __name__ == "__main__":
    main()
