#!/usr/bin/env bash
# Distillation teachers (paper Algorithm 1, lines 2-15): one ConsMAC policy per swarm size with the
# n7_rank preset, 7 minutes each on one CPU thread. Usage: teachers.sh N [N ...]
# The n = 7 teacher is the 30-minute headline run (runs/n7_rank_consmac).
cd "$(dirname "$0")/../.."
for n in "$@"; do
  consdecaf train --config training/experiments/presets/n7_rank.toml --algo consmac --seed 0 \
    --agents "$n" --time-budget-s 420 --out "runs/teachers/consmac_n$n" --no-progress
done
