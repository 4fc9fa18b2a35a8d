#!/usr/bin/env bash
# Table II as recorded in docs/results/archive/table2_plain_mappo_5min/table2.md (one core, ~45 min), with the experiment's recipe of
# that time (plain MAPPO, local rank for HD): run it from commit 5d06f58 or earlier. Since then
# `consdecaf experiment table2` trains presets/table2.toml (docs/results/table2/README.md).
cd "$(dirname "$0")/../.."  # the repository root
consdecaf experiment table2 --runs-dir runs/table2 --out docs/results --time-budget 300 --updates 100000 \
  --set env.accel_limit=2.0 --set model.hidden=128 --set lr=3e-4 --set epochs=5 --set minibatches=4 \
  --set sigma_mode='"learned"' --set sigma_start=0.5 --set num_envs=64
