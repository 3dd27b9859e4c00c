#!/usr/bin/env bash
# Outputs that a change of structure only must leave unchanged, for benchmarks/snapshot_compare.py:
#   bash benchmarks/snapshot.sh OUT_DIR      (in the repository root; about a minute on 2 cores)
# 3 BTM and 3 RT demonstrations, a tiny 30-step MPD on each and a tiny BESO on 6 OA demonstrations, 2 evaluation
# episodes of each. Run it before and after the change, then compare.
set -euo pipefail
OUT=$1
OA=${MPDIFF_OA_DATA:-../shared/data/obstacle_avoidance}
rm -rf "$OUT" && mkdir -p "$OUT"
export OMP_NUM_THREADS=1
CLI=(python3 -m mpdiff.cli)
for task in btm rt; do
  "${CLI[@]}" demos --task $task --num 3 --out "$OUT/$task" --no-progress > /dev/null
  "${CLI[@]}" train --data "$OUT/$task" --policy mpd --preset tiny --steps 30 --out "$OUT/run_$task" --no-progress \
    --data.val_fraction=0 > /dev/null
  "${CLI[@]}" eval "$OUT/run_$task" --task $task --episodes 2 --workers 1 --no-progress --out "$OUT/eval_$task.json" > /dev/null
done
"${CLI[@]}" train --data "$OA" --task oa --num-demos 6 --policy beso --preset tiny --steps 30 --out "$OUT/run_oa" \
  --no-progress > /dev/null
"${CLI[@]}" eval "$OUT/run_oa" --task oa --episodes 2 --workers 1 --no-progress --out "$OUT/eval_oa.json" > /dev/null
echo "snapshot -> $OUT"
