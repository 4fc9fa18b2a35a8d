#!/usr/bin/env bash
# Issue #22 item 3: plain MAPPO given ConsMAC's inputs (the flooded map and the match hint) on the
# 7-drone recipe of the shipped ConsMAC policy (presets/n7_ce1.toml), seeds 0-2, one thread each.
# `mappo_relay` is the MAPPO actor whose only messages are the relayed channels (here the map), so
# both sides read the same map and hint and differ only in ConsMAC's learned messages and CE module.
# Budget: 700 updates (6,400 env-steps each), the fewest the six ConsMAC runs of
# training_30min_n7/s20 reached in their 30 minutes (699-755): equal samples, independent of how
# busy the machine is (a wall-clock budget on a shared machine is not an equal budget).
# Resumable: a run with a checkpoint continues from it.
set -u
cd "$(dirname "$0")/../../.."
P=training/experiments/presets/n7_ce1.toml
R=docs/results/equal_inputs
for S in ${SEEDS:-0 1 2}; do
  out=runs/equal_inputs/mappo_map_hint_s$S
  if [ ! -f "$out/done" ]; then
    resume=""; [ -f "$out/checkpoint.pt" ] && resume="--resume"
    consdecaf train --config $P --algo mappo_relay --seed $S --threads 1 --no-progress \
      --updates 700 --time-budget-s 0 --out $out $resume || exit 1
    touch "$out/done"
  fi
  consdecaf eval $out/policy.pt --episodes 200 --json > $R/mappo_map_hint_s${S}_eval200.json
  cp $out/metrics.csv $R/mappo_map_hint_s${S}_metrics.csv
done
