"""What a drone does with each message it receives: commands, modes, setpoints, parameters
(the mission protocol's messages go to ``sitl_sim.mavlink.mission``).

Every COMMAND_LONG / COMMAND_INT is answered with a COMMAND_ACK addressed to its sender
(``UNSUPPORTED`` for commands this simulator does not implement). Every parameter request is
answered: PARAM_VALUE, or PARAM_ERROR for a name or index the vehicle does not have (as PX4's
``mavlink_parameters.cpp`` and ArduPilot 4.7 do; older firmware sent nothing at all).
"""

from __future__ import annotations

import math
import struct

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from .. import frames
from .. import modes as M
from ..params import INT_RANGE, int_params
from .mission import GLOBAL_FRAMES, MissionProtocol, RELATIVE_FRAMES
from .telemetry import build, Snapshot

ACK = mavlink.MAVLink_command_ack_message
FORCE_DISARM_MAGIC = 21196
# type_mask "ignore" bits (MAVLINK.md): position 1|2|4, velocity 8|16|32, acceleration 64|128|256.
IGNORE_POS, IGNORE_VEL, IGNORE_ACC = (1, 2, 4), (8, 16, 32), (64, 128, 256)
IGNORE_YAW = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
IGNORE_YAW_RATE = mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
# Frames of SET_POSITION_TARGET_LOCAL_NED each flavour takes, as its handler reads them.
# PX4 (mavlink_receiver.cpp): LOCAL_NED, and BODY_NED whose velocity and acceleration are turned by
# the vehicle's attitude and whose position is ignored; any other frame is refused.
# ArduCopter (GCS_MAVLINK_Copter): LOCAL_NED; LOCAL_OFFSET_NED, BODY_NED and BODY_OFFSET_NED
# positions are offsets from the vehicle, and the two body frames turn vectors (and the yaw) by
# its heading.
PX4_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED)
ARDUPILOT_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_NED,
                    mavlink.MAV_FRAME_BODY_OFFSET_NED)
ATT_IGNORE_RATES = (mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE,
                    mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE,
                    mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)
ATT_IGNORE_THRUST = mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
ATT_IGNORE_ATTITUDE = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
ON_REQUEST = (mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,)


def _param(x) -> float:
    """Command params: MAVSDK sends NaN for unused ones (PX4) or 0 (ArduPilot)."""
    return float(x)


class CommandHandler:
    """Dispatches messages of drone i to the autopilot and answers on its endpoint."""

    def __init__(self, sim):
        self.sim = sim
        self.rejected_setpoints = np.zeros(sim.n, int)
        self.missions = MissionProtocol(sim)

    def handle(self, i: int, msg) -> None:
        kind = msg.get_type()
        if kind in MissionProtocol.MESSAGES:
            self.missions.handle(i, msg)
            return
        fn = getattr(self, "on_" + kind.lower(), None)
        if fn is not None:
            fn(i, msg)

    # -- commands ----------------------------------------------------------------------------------
    def on_command_long(self, i: int, msg) -> None:
        p = [_param(getattr(msg, f"param{k}")) for k in range(1, 8)]
        self._command(i, msg, msg.command, p, None)

    def on_command_int(self, i: int, msg) -> None:
        p = [_param(msg.param1), _param(msg.param2), _param(msg.param3), _param(msg.param4),
             float(msg.x), float(msg.y), _param(msg.z)]
        self._command(i, msg, msg.command, p, msg.frame)

    def _location(self, i: int, p: list, frame: int | None) -> np.ndarray:
        """World ENU (3,) from a command's param5..7, the drone's own coordinates where unset
        (NaN; INT32_MAX or INT32_MIN in COMMAND_INT; lat/lon 0/0). COMMAND_INT in a global frame
        carries degE7, COMMAND_LONG degrees. The altitude is AMSL, except in a relative frame in the
        ArduPilot flavour: PX4 reads param7 of DO_REPOSITION and DO_ORBIT as AMSL whatever the frame
        (MAVSDK's do_orbit sends an AMSL altitude in MAV_FRAME_GLOBAL_RELATIVE_ALT)."""
        sim = self.sim
        if frame is not None:
            p = [math.nan if k in (4, 5) and abs(v) >= 2 ** 31 - 1 else v for k, v in enumerate(p)]
        scale = 1e-7 if frame is not None and frame in GLOBAL_FRAMES else 1.0
        lat, lon, alt = p[4] * scale, p[5] * scale, p[6]
        if frame in RELATIVE_FRAMES and sim.autopilot.ardupilot:
            alt = alt + sim.origin.alt + sim.homes[i, 2]
        here = sim.physics.pos[i]
        if math.isfinite(lat) and math.isfinite(lon) and not (lat == 0 and lon == 0):
            enu = np.array(sim.origin.to_enu(lat, lon, alt if math.isfinite(alt) else sim.origin.alt), float)
        else:
            enu = np.array([np.nan, np.nan, alt - sim.origin.alt])
        if not math.isfinite(alt):
            enu[2] = np.nan
        return np.where(np.isfinite(enu), enu, here)

    def _ack(self, i: int, msg, command: int, result: int) -> None:
        self.sim.endpoints[i].send(ACK(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _command(self, i: int, msg, command: int, p: list, frame: int | None) -> None:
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
        elif command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = ap.return_to_launch(i, pos)
            self._mode_entered(i, result)
        elif command == mavlink.MAV_CMD_DO_REPOSITION:
            flags = int(p[1]) if math.isfinite(p[1]) else 0
            yaw = frames.yaw_ned_to_enu(math.radians(p[3])) if math.isfinite(p[3]) else math.nan
            result = ap.reposition(i, self._location(i, p, frame), p[0], float(yaw),
                                   bool(flags & mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE), pos)
        elif command == mavlink.MAV_CMD_DO_ORBIT:
            centre = self._location(i, p, frame)
            given = [math.isfinite(v) and v != 0 for v in p[4:6]]
            result = ap.orbit(i, centre[:2] if all(given) else (math.nan, math.nan),
                              centre[2] if math.isfinite(p[6]) else math.nan, p[0], p[1], p[2], p[3], pos)
        elif command == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:     # param1 -1: keep the current item
            keep = not math.isfinite(p[0]) or p[0] < 0
            ok = keep or self.missions.set_current(i, int(p[0]))
            result = mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED
        elif command == mavlink.MAV_CMD_MISSION_START:              # param1 > 0: start at that item
            if math.isfinite(p[0]) and p[0] > 0 and not self.missions.set_current(i, int(p[0])):
                result = mavlink.MAV_RESULT_DENIED
            else:
                result = ap.set_mode(i, ap.modes.encode(M.MISSION), pos)
                self._mode_entered(i, result)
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
    def _heading(self, i: int) -> float:
        rot = self.sim.physics.rot[i]
        return float(np.arctan2(rot[1, 0], rot[0, 0]))

    def on_set_position_target_local_ned(self, i: int, msg) -> None:
        """A local target in a frame the flavour takes (``PX4_FRAMES``, ``ARDUPILOT_FRAMES``), and
        the yaw rate where the mask uses it."""
        ardupilot, frame = self.sim.autopilot.ardupilot, msg.coordinate_frame
        if frame not in (ARDUPILOT_FRAMES if ardupilot else PX4_FRAMES):
            self.rejected_setpoints[i] += 1
            return
        mask = msg.type_mask
        if frame == mavlink.MAV_FRAME_BODY_NED and not ardupilot:
            mask |= IGNORE_POS[0] | IGNORE_POS[1] | IGNORE_POS[2]      # PX4 ignores a body position

        def pick(values, bits):
            return np.array([v if not mask & b else np.nan for v, b in zip(values, bits)], float)

        pos_ned = pick((msg.x, msg.y, msg.z), IGNORE_POS)
        vel_ned = pick((msg.vx, msg.vy, msg.vz), IGNORE_VEL)
        acc_ned = pick((msg.afx, msg.afy, msg.afz), IGNORE_ACC)
        yaw = None if mask & IGNORE_YAW else float(frames.yaw_ned_to_enu(msg.yaw))
        yaw_rate = None if mask & IGNORE_YAW_RATE else -float(msg.yaw_rate)      # NED clockwise → ENU
        # A field the mask says is used must be a finite number (NaN there is rejected, not "unset").
        fields = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz)
        if any(not mask & b and not math.isfinite(v) for v, b in zip(fields, IGNORE_POS + IGNORE_VEL + IGNORE_ACC)):
            self.rejected_setpoints[i] += 1
            return
        body = frame in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)
        if body and not ardupilot:              # PX4: R(attitude) · FRD vector, all three axes or none
            rot = self.sim.physics.rot[i]
            vel, acc = (rot @ frames.rates_frd_to_flu(v) if np.isfinite(v).all() else np.full(3, np.nan)
                        for v in (vel_ned, acc_ned))
        elif body:                              # ArduCopter: turned by the heading; the yaw is relative
            heading = self._heading(i)
            vel, acc = frames.heading_to_enu(vel_ned, heading), frames.heading_to_enu(acc_ned, heading)
            pos_ned = frames.enu_to_ned(frames.heading_to_enu(pos_ned, heading))
            if yaw is not None:
                yaw = float(np.mod(heading - msg.yaw + np.pi, 2 * np.pi) - np.pi)
        else:
            vel, acc = frames.ned_to_enu(vel_ned), frames.ned_to_enu(acc_ned)
        origin = self.sim.homes[i] if frame == mavlink.MAV_FRAME_LOCAL_NED else self.sim.physics.pos[i]
        ok = self.sim.autopilot.setpoint(i, origin + frames.ned_to_enu(pos_ned), vel, acc, yaw, yaw_rate)
        self._setpoint_done(i, msg, ok)

    def _setpoint_done(self, i: int, msg, ok: bool) -> None:
        if not ok:
            self.rejected_setpoints[i] += 1
        elif self.sim.lockstep is not None:
            self.sim.lockstep.on_setpoint(i, msg.time_boot_ms * 1e-3, self.sim.time)

    def on_set_attitude_target(self, i: int, msg) -> None:
        """SET_ATTITUDE_TARGET (PX4 OFFBOARD, ArduCopter GUIDED): the quaternion (FRD in NED) and
        thrust, or body rates where the attitude is ignored, per the type_mask."""
        mask = msg.type_mask
        rates_used = [not mask & b for b in ATT_IGNORE_RATES]
        rates_frd = np.array([v if used else np.nan for v, used in
                              zip((msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate), rates_used)], float)
        thrust = None if mask & ATT_IGNORE_THRUST else float(msg.thrust)
        rot, yaw_rate = None, None
        try:
            if not mask & ATT_IGNORE_ATTITUDE:
                rot = frames.attitude_ned_to_enu(msg.q)
                if rates_used[2]:
                    yaw_rate = -float(msg.body_yaw_rate)        # PX4 yaw_sp_move_rate, NED → ENU
                rates = np.full(3, np.nan)
            elif any(rates_used):
                rot, rates = np.full((3, 3), np.nan), frames.rates_frd_to_flu(rates_frd)
            else:
                rates = np.full(3, np.nan)
        except ValueError:
            ok = False
        else:
            ok = (rot is not None or thrust is not None) and \
                self.sim.autopilot.attitude_setpoint(i, rot, thrust, rates, yaw_rate)
        self._setpoint_done(i, msg, ok)

    def on_manual_control(self, i: int, msg) -> None:
        """Sticks for POSCTL and ALTCTL (PX4 flavour; sitl_sim.manual)."""
        if self.sim.autopilot.ardupilot:
            return
        self.sim.autopilot.manual.input(i, msg.x, msg.y, msg.z, msg.r, self.sim.time)

    # -- parameters --------------------------------------------------------------------------------
    def _param_type(self, name: str) -> int:
        return int_params(self.sim.flavour).get(name, mavlink.MAV_PARAM_TYPE_REAL32)

    def _param_value(self, i: int, name: str) -> None:
        """PARAM_VALUE with the parameter's own type; an integer as the flavour encodes it: PX4
        its bytes in the float field, ArduPilot the value cast to float (``sitl_sim.params``)."""
        names = list(self.sim.params)
        kind, value = self._param_type(name), float(self.sim.params[name])
        if kind != mavlink.MAV_PARAM_TYPE_REAL32 and self.sim.flavour == "px4":
            value = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        self.sim.endpoints[i].send(mavlink.MAVLink_param_value_message(
            name.encode(), value, kind, len(names), names.index(name)))

    def _decoded(self, name: str, msg) -> float | None:
        """The value a PARAM_SET carries for ``name``, or None if it is out of the parameter's
        range. An integer type from a client on PX4 means bytewise encoding; a REAL32 one (what
        pymavlink scripts and MAVProxy send) is taken as the number it is, rounded for integers."""
        kind = self._param_type(name)
        value = msg.param_value
        if self.sim.flavour == "px4" and msg.param_type in INT_RANGE:
            value = float(struct.unpack("<i", struct.pack("<f", value))[0])
        if not (math.isfinite(value) and abs(value) < 1e6):
            return None
        if kind in INT_RANGE:
            lo, hi = INT_RANGE[kind]
            value = float(round(value))
            if not lo <= value <= hi:
                return None
        return float(value)

    def _param_error(self, i: int, msg, name: str, index: int, error: int) -> None:
        self.sim.endpoints[i].send(mavlink.MAVLink_param_error_message(
            msg.get_srcSystem(), msg.get_srcComponent(), name.encode(), index, error))

    def on_param_request_list(self, i: int, msg) -> None:
        for name in self.sim.params:
            self._param_value(i, name)

    def on_param_request_read(self, i: int, msg) -> None:
        names = list(self.sim.params)
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._param_value(i, names[msg.param_index])
            else:
                self._param_error(i, msg, "", msg.param_index, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)
        elif name in self.sim.params:
            self._param_value(i, name)
        else:
            self._param_error(i, msg, name, -1, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)

    def on_param_set(self, i: int, msg) -> None:
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
        if name not in self.sim.params:
            self._param_error(i, msg, name, -1, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)
            return
        value = self._decoded(name, msg)
        if value is not None:
            self.sim.set_param(name, value)
        else:   # ArduPilot's answer to NaN/inf; then the value it keeps, as a client waiting for one wants
            self._param_error(i, msg, name, -1, mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE)
        self._param_value(i, name)
