#!/bin/bash
# Table II with the current recipe (docs/results/archive/table2_rank_relay_credit/README.md); run from the repo root as
#   training/experiments/table2_local.sh hd_n5 hd_n6 hd_n7 hd_n8 &  training/experiments/table2_local.sh ptp_n5 ptp_n6 ptp_n7 ptp_n8
# then: consdecaf experiment table2 --runs-dir runs/s11/table2 --no-train --out docs/results/archive/table2_rank_relay_credit
# Settings: per-agent credit (local_reward 5) under both metrics,
# formation only (destination at the spawn centre), delta_obs 3 m, 600 s of training each.
# HD: MAPPO with the relayed rank (mappo_relay); PTP: MAPPO with the slot index (agent_id).
# RUNS (default runs/s11/table2) is where the runs go; SEED (default 0) the training seed; EXTRA adds training flags to every run,
# e.g. the separation charge of docs/results/archive/table2_separation_charge:
#   RUNS=runs/s14/table2_safe EXTRA="--local-collision 4 --proximity-radius 0.6" training/experiments/table2_local.sh ...
P=training/experiments/presets/n7_relay.toml
RUNS=${RUNS:-runs/s11/table2}
mkdir -p "$RUNS"
for job in "$@"; do
  metric=${job%_*}; N=${job#*_n}
  if [ "$metric" = hd ]; then model="--algo mappo_relay"; else model="--algo mappo --agent-id true --relay-rank false"; fi
  # shellcheck disable=SC2086  # EXTRA is a list of flags
  consdecaf train --config $P $model --metric $metric --delta-obs 3.0 --local-reward 5.0 --agents $N \
      --destination 0,0 --seed ${SEED:-0} --time-budget-s 600 --no-progress $EXTRA --out "$RUNS/${metric}_n$N" \
      > "$RUNS/${metric}_n$N.log" 2>&1
done
