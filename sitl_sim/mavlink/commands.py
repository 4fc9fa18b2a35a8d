"""What a drone does with each message it receives: commands, modes, setpoints, parameters.

Every COMMAND_LONG / COMMAND_INT is answered with a COMMAND_ACK addressed to its sender
(``UNSUPPORTED`` for commands this simulator does not implement).
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from .. import frames
from .telemetry import build, Snapshot

ACK = mavlink.MAVLink_command_ack_message
FORCE_DISARM_MAGIC = 21196
# type_mask "ignore" bits (MAVLINK.md): position 1|2|4, velocity 8|16|32, acceleration 64|128|256.
IGNORE_POS, IGNORE_VEL, IGNORE_ACC = (1, 2, 4), (8, 16, 32), (64, 128, 256)
IGNORE_YAW = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
ON_REQUEST = (mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,)


def _param(x) -> float:
    """Command params: MAVSDK sends NaN for unused ones (PX4) or 0 (ArduPilot)."""
    return float(x)


class CommandHandler:
    """Dispatches messages of drone i to the autopilot and answers on its endpoint."""

    def __init__(self, sim):
        self.sim = sim
        self.rejected_setpoints = np.zeros(sim.n, int)

    def handle(self, i: int, msg) -> None:
        kind = msg.get_type()
        fn = getattr(self, "on_" + kind.lower(), None)
        if fn is not None:
            fn(i, msg)

    # -- commands ----------------------------------------------------------------------------------
    def on_command_long(self, i: int, msg) -> None:
        p = [_param(getattr(msg, f"param{k}")) for k in range(1, 8)]
        self._command(i, msg, msg.command, p)

    def on_command_int(self, i: int, msg) -> None:
        p = [_param(msg.param1), _param(msg.param2), _param(msg.param3), _param(msg.param4),
             float(msg.x), float(msg.y), _param(msg.z)]
        self._command(i, msg, msg.command, p)

    def _ack(self, i: int, msg, command: int, result: int) -> None:
        self.sim.endpoints[i].send(ACK(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _command(self, i: int, msg, command: int, p: list) -> None:
        sim, ap = self.sim, self.sim.autopilot
        pos = sim.physics.pos
        after = None
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                result = ap.arm(i, pos)
            elif p[0] == 0.0:
                result = ap.disarm(i, force=p[1] == FORCE_DISARM_MAGIC)
            else:
                result = mavlink.MAV_RESULT_DENIED
        elif command == mavlink.MAV_CMD_NAV_TAKEOFF:
            result = ap.takeoff(i, self._takeoff_alt(i, p[6]), pos)
        elif command == mavlink.MAV_CMD_NAV_LAND:
            result = ap.land(i, pos)
        elif command == mavlink.MAV_CMD_DO_SET_MODE:
            if not all(math.isfinite(x) for x in p[:2]):
                result = mavlink.MAV_RESULT_DENIED
            else:
                result = ap.set_mode(i, ap.modes.from_command(p[0], p[1], p[2]), pos)
                self._mode_entered(i, result)
        elif command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            ok = math.isfinite(p[0]) and math.isfinite(p[1]) and sim.streams.set_interval(i, int(p[0]), p[1])
            result = mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_UNSUPPORTED
        elif command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            result = mavlink.MAV_RESULT_ACCEPTED if math.isfinite(p[0]) else mavlink.MAV_RESULT_DENIED
            if result == mavlink.MAV_RESULT_ACCEPTED:
                mid = int(p[0])
                after = mavlink.MAVLink_message_interval_message(mid, sim.streams.get_interval_us(i, mid))
        elif command in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            mid = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
                mid = int(p[0]) if math.isfinite(p[0]) else -1
            if mid in sim.streams.col or mid in ON_REQUEST:
                after = build(sim, Snapshot(sim), i, mid)
                result = mavlink.MAV_RESULT_ACCEPTED
            else:
                result = mavlink.MAV_RESULT_UNSUPPORTED
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        self._ack(i, msg, command, result)
        if after is not None:
            sim.endpoints[i].send(after)

    def _takeoff_alt(self, i: int, param7: float):
        """Takeoff altitude above home: PX4 reads param7 as AMSL, ArduCopter as relative."""
        if not math.isfinite(param7):
            return None
        if self.sim.autopilot.ardupilot:
            return param7 if param7 > 0 else None
        home_amsl = self.sim.origin.alt + self.sim.homes[i, 2]
        if param7 < home_amsl - 1.0:   # clearly not AMSL: a script that sent a relative altitude
            return param7 if param7 > 0 else None
        return param7 - home_amsl

    def on_set_mode(self, i: int, msg) -> None:
        ap = self.sim.autopilot
        result = ap.set_mode(i, int(msg.custom_mode), self.sim.physics.pos)
        self._mode_entered(i, result)
        self._ack(i, msg, mavlink.MAV_CMD_DO_SET_MODE, result)

    def _mode_entered(self, i: int, result: int) -> None:
        if result == mavlink.MAV_RESULT_ACCEPTED and self.sim.lockstep is not None:
            self.sim.lockstep.on_mode(i)

    # -- setpoints ---------------------------------------------------------------------------------
    def on_set_position_target_local_ned(self, i: int, msg) -> None:
        if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED:
            self.rejected_setpoints[i] += 1
            return
        mask = msg.type_mask

        def pick(values, bits):
            return np.array([v if not mask & b else np.nan for v, b in zip(values, bits)], float)

        home = self.sim.homes[i]
        pos_ned = pick((msg.x, msg.y, msg.z), IGNORE_POS)
        vel_ned = pick((msg.vx, msg.vy, msg.vz), IGNORE_VEL)
        acc_ned = pick((msg.afx, msg.afy, msg.afz), IGNORE_ACC)
        yaw = None if mask & IGNORE_YAW else float(frames.yaw_ned_to_enu(msg.yaw))
        # A field the mask says is used must be a finite number (NaN there is rejected, not "unset").
        fields = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz)
        if any(not mask & b and not math.isfinite(v) for v, b in zip(fields, IGNORE_POS + IGNORE_VEL + IGNORE_ACC)):
            self.rejected_setpoints[i] += 1
            return
        ok = self.sim.autopilot.setpoint(i, home + frames.ned_to_enu(pos_ned), frames.ned_to_enu(vel_ned),
                                         frames.ned_to_enu(acc_ned), yaw)
        if not ok:
            self.rejected_setpoints[i] += 1
        elif self.sim.lockstep is not None:
            self.sim.lockstep.on_setpoint(i, msg.time_boot_ms * 1e-3, self.sim.time)

    # -- parameters --------------------------------------------------------------------------------
    def _param_value(self, i: int, name: str) -> None:
        names = list(self.sim.params)
        self.sim.endpoints[i].send(mavlink.MAVLink_param_value_message(
            name.encode(), float(self.sim.params[name]), mavlink.MAV_PARAM_TYPE_REAL32,
            len(names), names.index(name)))

    def on_param_request_list(self, i: int, msg) -> None:
        for name in self.sim.params:
            self._param_value(i, name)

    def on_param_request_read(self, i: int, msg) -> None:
        names = list(self.sim.params)
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._param_value(i, names[msg.param_index])
        elif name in self.sim.params:
            self._param_value(i, name)

    def on_param_set(self, i: int, msg) -> None:
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
        if name not in self.sim.params:
            return
        if math.isfinite(msg.param_value) and abs(msg.param_value) < 1e6:
            self.sim.set_param(name, float(msg.param_value))
        self._param_value(i, name)
