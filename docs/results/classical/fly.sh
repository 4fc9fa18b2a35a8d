#!/usr/bin/env bash
# Flights of docs/results/classical/README.md: the default mission (8 drones, a drop-out every 100
# control periods down to 5, guard 0.4 m) at speedup 1, the classical controller and the bundled
# student interleaved on the same seeds, so both meet the same machine load.
#   bash docs/results/classical/fly.sh runs/classical_fly
set -euo pipefail
out=${1:-runs/classical_fly}
for seed in ${SEEDS:-0 1 2}; do
  for policy in classical bundled; do
    consdecaf fly --policy $policy --speedup 1 --seed $seed --quiet --no-plot --out $out/${policy}_s$seed > /dev/null
  done
done
python docs/results/classical/fly_table.py "$out"
