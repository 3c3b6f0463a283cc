#!/usr/bin/env bash
# The refinement table of docs/refinement.md for one checkpoint and one BOP split: the network alone, the mask fit,
# the region refiner from the network's pose, and refine=True (hypotheses and verification), on the same
# detections of one network pass per image (scripts/compare_refinement.py), with the time per image and per
# detection.
#
#   bash scripts/refine_table.sh CHECKPOINT DATA SPLIT OUT [compare_refinement.py options ...]
#
# e.g. bash scripts/refine_table.sh assets/checkpoints/objects.safetensors $DATA/objects_test test $EVAL/objects_table
#      bash scripts/refine_table.sh assets/checkpoints/lmo.safetensors $LMO test $EVAL/lmo_table --models $LMO/models
#
# Writes OUT/<variant>/{report.md,report.json,results.csv}, OUT/summary.json and OUT/summary.md (the table, also
# printed), and OUT/command.txt. One torch thread, niced, so the times compare between runs on a shared machine
# (THREADS=N to change). Extra options go to compare_refinement.py: --max-images N, --variants ..., --models DIR,
# --region-option NAME=JSON.
#
# Environment: PYTHON (default: the repository's .venv/bin/python, else python3).
set -euo pipefail

if [[ $# -lt 4 ]]; then
    echo "usage: bash scripts/refine_table.sh CHECKPOINT DATA SPLIT OUT [compare_refinement.py options ...]" >&2
    exit 2
fi
CKPT=$1 DATA=$2 SPLIT=$3 OUT=$4
shift 4
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
PYTHON=${PYTHON:-}
if [[ -z $PYTHON ]]; then
    if [[ -x $HERE/.venv/bin/python ]]; then PYTHON=$HERE/.venv/bin/python; else PYTHON=python3; fi
fi
THREADS=${THREADS:-1}
mkdir -p "$OUT"
CMD=(nice -n 10 env OMP_NUM_THREADS="$THREADS" DEEP6DPOSE_THREADS="$THREADS" PYTHONPATH="$HERE"
     "$PYTHON" "$HERE/scripts/compare_refinement.py" --checkpoint "$CKPT" --data "$DATA" --split "$SPLIT" --out "$OUT"
     "$@")
printf '%q ' "${CMD[@]}" > "$OUT/command.txt"
echo >> "$OUT/command.txt"
"${CMD[@]}" 2> "$OUT/progress.log"
echo
echo "(table: $OUT/summary.md; command: $OUT/command.txt)"
