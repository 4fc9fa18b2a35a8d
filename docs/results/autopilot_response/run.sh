#!/usr/bin/env bash
# How each autopilot follows the bridge's setpoints (acceleration doublets, velocity steps; fits of
# gain, dead time, time constant and jerk limit): real ArduCopter SITL with default parameters
# (ARMING_CHECK 0 aside) and our simulator's two flavours. About 1 minute each.
set -eu
cd "$(dirname "$0")/../../.."
R=docs/results/autopilot_response
export RUN=$(mktemp -d)
../shared/ardupilot-sitl/start.sh 1 14990
python scripts/step_response.py tcp:127.0.0.1:5760 --json $R/arducopter_sitl.json
../shared/ardupilot-sitl/stop.sh
python -m sitl_sim --autopilot ardupilot --tcp 47760 & SIM=$!; sleep 4
python scripts/step_response.py tcp:127.0.0.1:47760 --json $R/ours_ardupilot.json; kill $SIM
python -m sitl_sim --autopilot px4 --base-port 47580 --client-port 47540 & SIM=$!; sleep 4
python scripts/step_response.py udpin:0.0.0.0:47540 --json $R/ours_px4.json; kill $SIM
