#!/usr/bin/env bash
# The classical controller at 16, 32 and 64 drones (docs/results/large_swarms/README.md), every
# number from this file:   bash docs/results/large_swarms/run.sh     (from the repository root)
# `--agents N` beyond 8 grows the spawn square and the episode by EnvConfig.for_swarm's rule.
set -euo pipefail
out=docs/results/large_swarms
for n in 16 32; do
  for shape in default grid; do   # default = the n-ring beyond 8 drones
    consdecaf eval classical --agents $n --shape $shape --episodes 50 --guard 0.4 --json > $out/classical_${shape}_n$n.json
  done
done
for shape in default grid; do   # 64 drones: 10 episodes (each drone solves a 64 x 64 matching every period)
  consdecaf eval classical --agents 64 --shape $shape --episodes 10 --guard 0.4 --json > $out/classical_${shape}_n64.json
done
# the 92 % at 16 drones of docs/results/classical: the same scenario (spawn ±2 m, 200 steps) and
# seed, with the map-wide matching; and 200 more episodes on another seed in the scaled scenario
consdecaf eval classical --agents 16 --episodes 50 --guard 0.4 --spawn-half-width 2 --episode-length 200 \
  --json > $out/classical_default_n16_unscaled.json
consdecaf eval classical --agents 16 --episodes 200 --seed 1 --guard 0.4 --json > $out/classical_default_n16_seed1.json
# the oracle's cost per swarm size (exact, branch and bound)
python scripts/oracle_cost.py --sizes 8,16,32,64 --swarms 5 --json $out/oracle_cost.json
# the network distilled from the classical controller (its map hint), 8-32 drones, and its checks
consdecaf distill classical:n_max=32 --sizes 8,16,24,32 --student mappo_relay \
  --student-config training/experiments/presets/student_classical.toml --steps-per-teacher 120000 \
  --iterations 10000 --dagger-rounds 3 --dagger-steps 60000 --dagger-iterations 5000 \
  --eval-episodes 50 --out runs/student_classical/map_8to32.pt --json > $out/student_classical_distill.json
mkdir -p $out/policies && cp runs/student_classical/map_8to32.pt $out/policies/student_classical_8to32.pt
for n in 16 32; do
  consdecaf eval $out/policies/student_classical_8to32.pt --agents $n --episodes 50 --guard 0.4 --json \
    > $out/student_classical_n$n.json
done
consdecaf experiment ablate $out/policies/student_classical_8to32.pt --agents 16 --episodes 50 \
  --out $out/ablate_student_classical
