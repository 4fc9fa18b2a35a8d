#!/usr/bin/env bash
# The separation guard keeps clear of a neighbour gone silent for --obstacle-memory (10 s) after
# the policy stops counting it (docs/safety.md, "A neighbour gone silent"). A/B on the same machine
# in the same hour: every case flown with --obstacle-memory 10 and 0 (0: forgotten with the policy
# after --neighbour-timeout 0.5 s, as before), one after the other.
#  - stall: one `consdecaf agent` process of five stopped with SIGSTOP for 2 s at 1, 4 and 7 s of
#    policy flight (scripts/stall_one_controller.py), PX4 with accelerations, PX4 with velocities,
#    ArduPilot with the default (auto: velocities);
#  - the quiet lockstep default mission (8 → 5), both flavours, --setpoint auto: what the memory
#    costs the re-forming.
# Usage: bash docs/results/safety/obstacle_memory/run.sh   (from the repository root; resumable;
# about 30 min on 2 cores beside other jobs). Then: python scripts/obstacle_memory_table.py.
set -uo pipefail
runs=runs/obstacle_memory
mkdir -p $runs
done_() { [ -f "$runs/$1/summary.json" ] || [ -f "$runs/$1/result.json" ]; }
for at in 1 4 7; do
  for case in "px4 accel" "px4 velocity" "ardupilot auto"; do
    set -- $case
    for mem in 10 0; do
      n=stall_$1_$2_at${at}_m$mem
      done_ $n && continue
      python scripts/stall_one_controller.py --autopilot $1 --setpoint $2 --at $at --stall 2 --duration 15 \
        --obstacle-memory $mem --out $runs/$n > $runs/$n.txt 2>&1
    done
  done
done
for ap in px4 ardupilot; do
  for mem in 10 0; do
    n=lockstep_${ap}_auto_s0_m$mem
    done_ $n && continue
    consdecaf fly --quiet --no-plot --base-port 41580 --client-port 41540 --speedup 5 --seed 0 --autopilot $ap \
      --obstacle-memory $mem --out $runs/$n > $runs/$n.txt 2>&1
  done
done
