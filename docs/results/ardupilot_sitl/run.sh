#!/usr/bin/env bash
# Real ArduCopter SITL (../shared/ardupilot-sitl, default parameters but ARMING_CHECK 0) against our
# simulator's ArduPilot flavour, shaped (sitl_sim/shaping.py) and not (PSC_JERK_XY 0): the same
# homes (a line, 1.5 m apart), the same flights, one drone dropped at 20 s; then the default
# mission (8 -> 5, lockstep) in our two flavours. Real SITL runs at half speed (fly_real.py).
# Usage: bash docs/results/ardupilot_sitl/run.sh   (from anywhere; about 40 min on 2 busy cores)
set -eu
cd "$(dirname "$0")/../../.."
R=docs/results/ardupilot_sitl; runs=runs/ardupilot_sitl
mkdir -p $runs $R/summaries $R/default_mission
real() { name=$1; shift; python $R/fly_real.py "$1" $runs/real_$name "${@:2}" || true; }
ours() { name=$1; shift; bash $R/fly_ours.sh "$1" $runs/ours_$name "${@:2}"; }
C="--policy classical --drop-every 200 --drop-floor 4"   # 5 drones -> 4
S="--drop-every 200 --drop-floor 5"                      # the bundled student, 6 drones -> 5
for w in real ours; do
  $w classical_velocity_5to4 5 $C --setpoint velocity --velocity-lead 0.5
  $w classical_accel_5to4 5 $C --setpoint accel
  $w classical_auto_5to4 5 $C
  $w student_velocity_L0.5_6to5 6 $S --setpoint velocity --velocity-lead 0.5
  $w student_auto_6to5 6 $S
  $w student_auto_6to5_seed1 6 $S --seed 1
done
real classical_velocity_5to4_sitl_full_speed 5 $C --setpoint velocity --velocity-lead 0.5 --sitl-speedup 1
for L in 0.2 0.4 0.8; do ours student_velocity_L${L}_6to5 6 $S --setpoint velocity --velocity-lead $L; done
ours student_accel_6to5 6 $S --setpoint accel
ours student_accel_5 5 --setpoint accel --drop-every 0 --max-time 20
ours student_velocity_L0.5_5 5 --setpoint velocity --velocity-lead 0.5 --drop-every 0 --max-time 20
ours student_auto_5 5 --drop-every 0 --max-time 20
unshaped() { name=$1; shift; PSC_JERK_XY=0 bash $R/fly_ours.sh "$1" $runs/ours_unshaped_$name "${@:2}"; }
unshaped student_accel_5 5 --setpoint accel --drop-every 0 --max-time 20
unshaped student_velocity_L0.5_6to5 6 $S --setpoint velocity --velocity-lead 0.5
unshaped student_accel_6to5 6 $S --setpoint accel
fly() { python -m consdecaf.cli fly --speedup 5 --no-plot --quiet --base-port 31580 --client-port 31540 "$@" > /dev/null || true; }
for s in 0 1; do   # the default mission, 8 -> 5
  fly --seed $s --autopilot px4 --out $runs/default_px4_student_auto_s$s
  fly --seed $s --autopilot ardupilot --out $runs/default_ardupilot_student_auto_s$s
  fly --seed $s --autopilot ardupilot --setpoint accel --out $runs/default_ardupilot_student_accel_s$s
  for L in 0.4 0.5; do
    fly --seed $s --autopilot ardupilot --setpoint velocity --velocity-lead $L --out $runs/default_ardupilot_student_velocity_L${L}_s$s
  done
  fly --seed $s --autopilot ardupilot --policy classical --out $runs/default_ardupilot_classical_auto_s$s
done
for d in $runs/*/; do
  n=$(basename $d); [ -f $d/summary.json ] || continue
  case $n in default_*) cp $d/summary.json $R/default_mission/${n#default_}.json ;; *) cp $d/summary.json $R/summaries/$n.json ;; esac
done
{ python $R/table.py $R/summaries; echo; python $R/table.py $R/default_mission; } > $R/tables.md
