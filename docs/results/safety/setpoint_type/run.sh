#!/usr/bin/env bash
# Acceleration against velocity setpoints (docs/safety.md), on the same seeds, both flavours of
# the simulator: the quiet lockstep default mission, free-running overload (30 ms injected per
# decision, two CPU hogs, speed-up 5; the case of test_free_running_on_an_overloaded_machine_...),
# and one controller process stopped with SIGSTOP for 2 s (scripts/stall_one_controller.py).
# Usage: bash docs/results/safety/setpoint_type/run.sh   (from the repository root; about 1.5 hours
# on 2 cores shared with other jobs). It ends by writing summaries/*.json, results.json and tables.md here.
set -euo pipefail
runs=runs/setpoint_type
mkdir -p $runs
fly() { consdecaf fly --quiet --no-plot --base-port 31580 --client-port 31540 "$@"; }
for ap in px4 ardupilot; do
  for sp in accel velocity; do
    for seed in 0 1; do
      fly --speedup 5 --seed $seed --autopilot $ap --setpoint $sp --out $runs/lockstep_${ap}_${sp}_s$seed \
        > $runs/lockstep_${ap}_${sp}_s$seed.txt
    done
  done
done
for sp in accel velocity; do   # the neighbours keep a silent drone for 1.5 s, as in the last stall runs below
  for seed in 0 1; do
    fly --speedup 5 --seed $seed --setpoint $sp --neighbour-timeout 1.5 --out $runs/lockstep_px4_${sp}_s${seed}_nt1.5 \
      > $runs/lockstep_px4_${sp}_s${seed}_nt1.5.txt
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
for at in 1 4 7; do
  for ap in px4 ardupilot; do
    for sp in accel velocity; do
      python scripts/stall_one_controller.py --autopilot $ap --setpoint $sp --at $at --stall 2 --duration 15 \
        --out $runs/stall_${ap}_${sp}_at$at > $runs/stall_${ap}_${sp}_at$at.txt
    done
  done
  for sp in accel velocity; do   # the neighbours keep a silent drone for 1.5 s (PX4's 1 s COM_OF_LOSS_T + braking)
    python scripts/stall_one_controller.py --autopilot px4 --setpoint $sp --at $at --stall 2 --duration 15 \
      --neighbour-timeout 1.5 --out $runs/stall_px4_${sp}_at${at}_nt1.5 > $runs/stall_px4_${sp}_at${at}_nt1.5.txt
  done
done
out=docs/results/safety/setpoint_type
mkdir -p $out/summaries
for d in $runs/*/; do   # each flight's summary.json (or the stall script's result.json); not the logs
  n=$(basename $d)
  if [ -f $d/summary.json ]; then cp $d/summary.json $out/summaries/$n.json; else cp $d/result.json $out/summaries/$n.json; fi
done
python scripts/setpoint_table.py $runs $out > $out/tables.md
