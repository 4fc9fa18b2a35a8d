#!/bin/bash
# bench fly at 64 drones (1x) and 32 drones (5x), 10 s each, three rounds alternating a checkout of
# the code before (BEFORE) and this tree; OUT gets <side>_<drones>_<i>.json and runs.log
: "${BEFORE:?set BEFORE to a checkout of the commit to compare against}"
OUT=${OUT:-runs/bench_fly_quiet}
mkdir -p "$OUT"
HERE=$(cd "$(dirname "$0")/../../../../.." && pwd)
for i in 1 2 3; do
  for side in before after; do
    dir=$HERE; [ $side = before ] && dir=$BEFORE
    echo "=== $i $side $(date +%T) $(cat /proc/loadavg)" | tee -a "$OUT/runs.log"
    for spec in "64 1" "32 5"; do
      set -- $spec
      (cd "$dir" && PYTHONPATH=$dir timeout 400 python -m consdecaf.cli bench fly --drones $1 --speedup $2 --seconds 10 \
        --json > "$OUT/${side}_$1_$i.json" 2> "$OUT/${side}_$1_$i.err")
    done
  done
done
python "$HERE/scripts/bench_fly_summary.py" "$OUT"
