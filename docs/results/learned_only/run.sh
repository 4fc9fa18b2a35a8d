#!/usr/bin/env bash
# Issue #22 item 4: the learned-only grid. ConsMAC, ConsMAC without its CE module and plain MAPPO,
# each with only a drone's own observation, learned messages and the local-rank one-hot
# (presets/n7_learned.toml: n = 7, delta_obs 2 m), seeds 0-2; then the sanity check at n = 5,
# delta_obs 3 m, seed 0. Budget: 700 updates of 6,400 env-steps each, the equal-samples budget of
# ../equal_inputs/ (the fewest the six 30-minute ConsMAC runs reached). One thread a run.
# Resumable: a run with a checkpoint continues from it; a finished and evaluated run is skipped.
#   ALGOS="consmac mappo" SEEDS="0" bash run.sh     # a part of the grid
#   SANITY=0 bash run.sh                            # skip the n = 5 runs
set -u
cd "$(dirname "$0")/../../.."
P=training/experiments/presets/n7_learned.toml
R=docs/results/learned_only
one() {  # one <name> <algo> <seed> [extra train flags...]
  local name=$1 algo=$2 seed=$3; shift 3
  local out=runs/learned_only/$name
  if [ ! -f "$out/done" ]; then
    local resume=""; [ -f "$out/checkpoint.pt" ] && resume="--resume"
    consdecaf train --config $P --algo "$algo" --seed "$seed" --threads 1 --no-progress \
      --updates 700 --time-budget-s 0 --out "$out" $resume "$@" || exit 1
    touch "$out/done"
  fi
  if [ ! -f $R/${name}_eval200.json ]; then
    consdecaf eval "$out/policy.pt" --episodes 200 --json > $R/${name}_eval200.json.tmp || exit 1
    mv $R/${name}_eval200.json.tmp $R/${name}_eval200.json
  fi
  cp "$out/metrics.csv" $R/${name}_metrics.csv
}
for S in ${SEEDS:-0 1 2}; do
  for A in ${ALGOS:-consmac mappo consmac_no_ce}; do one "${A}_s$S" "$A" "$S"; done
done
if [ "${SANITY:-1}" = 1 ]; then
  for A in ${ALGOS:-consmac mappo consmac_no_ce}; do
    one "${A}_n5_d3_s0" "$A" 0 --agents 5,5 --delta-obs 3
  done
fi
