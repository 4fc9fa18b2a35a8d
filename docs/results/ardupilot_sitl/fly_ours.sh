#!/usr/bin/env bash
# One flight of our simulator's ArduPilot flavour (lockstep, at most 5x) at the end-to-end test's
# homes (a line, 1.5 m apart), over TCP like ArduPilot SITL, flown by `consdecaf fly` with the rest.
# usage: fly_ours.sh N OUT fly-args...      (from the repository root)
# PSC_JERK_XY=0 fly_ours.sh ...: with the flavour's shaping off (PARAM_SET before the flight)
set -eu
N=$1; OUT=$2; shift 2
B=$(python -c "import sys; sys.path.insert(0, 'tests'); from bridge_helpers import free_tcp_block; print(free_tcp_block($N))")
H=$(python -c "print(';'.join(f'{1.5*i:g},0' for i in range($N)))")
U=$(python -c "print(','.join(f'tcp:127.0.0.1:{$B + 10*i}' for i in range($N)))")
python -m sitl_sim --drones $N --autopilot ardupilot --tcp $B --homes "$H" --lockstep --speedup 5 \
    --status-period 0 > /dev/null 2>&1 & SIM=$!
trap 'kill $SIM 2>/dev/null || true' EXIT
sleep 4
if [ -n "${PSC_JERK_XY:-}" ]; then
  python - "tcp:127.0.0.1:$B" "$PSC_JERK_XY" <<'PY'
import sys
from pymavlink import mavutil
m = mavutil.mavlink_connection(sys.argv[1], source_system=250)
m.wait_heartbeat(timeout=10)
m.param_set_send("PSC_JERK_XY", float(sys.argv[2]))
ack = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=5)
assert ack is not None and ack.param_id == "PSC_JERK_XY" and ack.param_value == float(sys.argv[2]), ack
m.close()
PY
fi
python -m consdecaf.cli fly --connect $U --lockstep --speedup 5 --out $OUT --no-plot --quiet "$@" > /dev/null || true
