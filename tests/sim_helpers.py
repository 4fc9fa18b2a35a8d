"""Shared helpers of the simulator tests: a simulator stepped only while a pymavlink client waits."""

import math

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from sitl_sim import Simulator
from sitl_sim.testing import free_port_bases, take_off

MISSION = 0


class Stepped:
    """A simulator that runs only while the test waits for something, and one pymavlink client."""

    def __init__(self, autopilot="px4", booted=True, **kw):
        vb, cb = free_port_bases(1)
        self.sim = Simulator(num_drones=1, speedup=0, autopilot=autopilot, vehicle_base=vb, client_base=cb,
                             bind_host="127.0.0.1", **kw)
        self.m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{cb}", source_system=255)
        # booted: past the ArduPilot flavour's estimator start (ekf_delay_s), so it can arm
        self.sim.run_for(max(0.2, self.sim.autopilot.ekf_delay_s) if booted else 0.2)
        assert self.m.wait_heartbeat(timeout=5) is not None
        self.origin = self.sim.origin

    def close(self):
        self.m.close()
        self.sim.close()

    def step(self, seconds):
        self.sim.run_for(seconds)

    def recv(self, kinds, pred=lambda msg: True, within=5.0, step=0.02):
        """The next message of ``kinds`` that satisfies ``pred``, within ``within`` s of vehicle time."""
        end = self.sim.time + within
        while True:
            msg = self.m.recv_match(type=kinds, blocking=False)
            if msg is None:
                if self.sim.time >= end:
                    return None
                self.sim.run_for(step)
            elif pred(msg):
                return msg

    def drain(self):
        while self.m.recv_match(blocking=False) is not None:
            pass

    def command(self, cmd, *params, frame=None, x=0, y=0):
        self.drain()
        p = list(params) + [math.nan] * (7 - len(params))
        if frame is None:
            self.m.mav.command_long_send(1, 1, cmd, 0, *p)
        else:
            self.m.mav.command_int_send(1, 1, frame, cmd, 0, 0, *p[:4], x, y, p[6])
        ack = self.recv("COMMAND_ACK", lambda a: a.command == cmd)
        assert ack is not None, f"no COMMAND_ACK for {cmd}"
        return ack.result

    def latlon(self, east, north):
        lat, lon, _ = self.origin.to_geodetic(np.array([[east, north, 0.0]]))
        return float(lat[0]), float(lon[0])

    def upload(self, items, mission_type=MISSION):
        """The pymavlink side of an upload: answer each request with the item asked for."""
        self.drain()
        self.m.mav.mission_count_send(1, 1, len(items), mission_type)
        asked = []
        while True:
            msg = self.recv(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"])
            assert msg is not None, "the vehicle stopped answering the upload"
            if msg.get_type() == "MISSION_ACK":
                return msg.type, asked
            asked.append((msg.get_type(), msg.seq))
            self.m.mav.send(items[msg.seq])

    def download(self, mission_type=MISSION):
        self.drain()
        self.m.mav.mission_request_list_send(1, 1, mission_type)
        count = self.recv("MISSION_COUNT", lambda c: c.mission_type == mission_type)
        assert count is not None
        items = []
        for seq in range(count.count):
            self.m.mav.mission_request_int_send(1, 1, seq, mission_type)
            items.append(self.recv("MISSION_ITEM_INT", lambda it: it.seq == seq))
        self.m.mav.mission_ack_send(1, 1, mavlink.MAV_MISSION_ACCEPTED, mission_type)
        return items

    def item(self, seq, command, east=None, north=None, alt=0.0, p=(0, 0, 0, 0), mission_type=MISSION,
             frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
        x = y = 0
        if east is not None:
            lat, lon = self.latlon(east, north)
            x, y = int(round(lat * 1e7)), int(round(lon * 1e7))
        return mavlink.MAVLink_mission_item_int_message(1, 1, seq, frame, command, int(seq == 0), 1, *p,
                                                        x, y, alt, mission_type)

    def take_off(self, alt=2.0):
        take_off(self.sim, alt, settle_s=5.0)
