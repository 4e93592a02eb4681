#!/usr/bin/env bash
# The fusion-defaults table of docs/model_training.md: polysense eval on the first 14 data/eval objects with
# registered and with ground-truth poses, for three fusion settings. Writes out/sweep/<name>/eval.md; prints
# merged F@0.05 per view count (reference view: the first input, as measured). Usage: bash docs/fusion_sweep.sh [DATASET]
set -euo pipefail
data=${1:-data/eval}
py=${PY:-.venv/bin/python}
run() {
  name=$1; shift
  "$py" -m polysense.cli eval --dataset "$data" --split all --max-objects 14 --points 8192 \
    --reference first --out "out/sweep/$name" "$@" > /dev/null
  printf '%-28s' "$name"
  "$py" -c "import json,sys; d=json.load(open('out/sweep/$name/eval.json'))['by_views']; print(' / '.join(f\"{d[k]['merged_fscore@0.05']:.3f}\" for k in ('1','2','4','8')))"
}
run filter_registered
# carve_registered (--carve-estimated-poses) was removed from the package; run this row at git commit caca76d
run carve_gt --oracle-poses
run neither_gt --oracle-poses --carve-dilate-px None
