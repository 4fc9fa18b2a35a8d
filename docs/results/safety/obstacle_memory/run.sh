#!/usr/bin/env bash
# The separation guard keeps clear of a neighbour gone silent (or leaving) for --obstacle-memory
# (default 10 s) after the policy has stopped counting it (docs/safety.md, "A silent neighbour").
# The same cases as ../setpoint_type/run.sh, flown with it: the quiet lockstep default mission, the
# free-running overload (30 ms injected per decision, two CPU hogs, speed-up 5) and one controller
# process stopped with SIGSTOP for 2 s, on both flavours and both setpoint types.
# Usage: bash docs/results/safety/obstacle_memory/run.sh   (from the repository root; about 40 min
# on 2 cores shared with other jobs). Writes summaries/*.json, results.json and tables.md here.
set -euo pipefail
runs=runs/obstacle_memory
mkdir -p $runs
fly() { consdecaf fly --quiet --no-plot --base-port 41580 --client-port 41540 "$@"; }
for ap in px4 ardupilot; do
  for sp in accel velocity; do
    for seed in 0 1; do
      fly --speedup 5 --seed $seed --autopilot $ap --setpoint $sp --out $runs/lockstep_${ap}_${sp}_s$seed \
        > $runs/lockstep_${ap}_${sp}_s$seed.txt
    done
  done
done
for at in 1 4 7; do
  for ap in px4 ardupilot; do
    for sp in accel velocity; do
      python scripts/stall_one_controller.py --autopilot $ap --setpoint $sp --at $at --stall 2 --duration 15 \
        --out $runs/stall_${ap}_${sp}_at$at > $runs/stall_${ap}_${sp}_at$at.txt
    done
  done
done
python -c "while True: pass" & h1=$!; python -c "while True: pass" & h2=$!
trap 'kill $h1 $h2 2>/dev/null || true' EXIT
for rep in 1 2 3; do
  for ap in px4 ardupilot; do
    for sp in accel velocity; do
      fly --drones 6 --drop-every 60 --drop-floor 5 --max-time 15 --seed 1 --speedup 5 --realtime --force \
        --inject-decision-delay 0.03 --autopilot $ap --setpoint $sp --out $runs/overload_${ap}_${sp}_r$rep \
        > $runs/overload_${ap}_${sp}_r$rep.txt || true   # exits 1 when every drone ended in a failsafe
    done
  done
done
kill $h1 $h2
out=docs/results/safety/obstacle_memory
mkdir -p $out/summaries
for d in $runs/*/; do
  n=$(basename $d)
  if [ -f $d/summary.json ]; then cp $d/summary.json $out/summaries/$n.json; else cp $d/result.json $out/summaries/$n.json; fi
done
python scripts/setpoint_table.py $runs $out > $out/tables.md
