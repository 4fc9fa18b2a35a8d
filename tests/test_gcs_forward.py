"""``consdecaf fly --gcs``: a ground station (here pymavlink, listening as QGroundControl does on a
UDP port) sees every vehicle of the flying fleet, and what it sends reaches none of them."""

from __future__ import annotations

import json
import threading
import time

import pytest
from pymavlink import mavutil

from bridge_helpers import consdecaf, free_udp_block, tiny_policy


class GroundStation(threading.Thread):
    """Listens like a GCS; every 0.2 s asks each vehicle it has heard to LAND (DO_SET_MODE and
    NAV_LAND): a forwarder that passed anything back would end the flight."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
        self.kinds: dict[int, set] = {}
        self.sent = 0
        self.stop = threading.Event()

    def run(self) -> None:
        m = mavutil.mavlink
        next_send = 0.0
        while not self.stop.is_set():
            msg = self.conn.recv_match(blocking=True, timeout=0.1)
            if msg is not None and msg.get_type() != "BAD_DATA":
                self.kinds.setdefault(msg.get_srcSystem(), set()).add(msg.get_type())
            if self.kinds and time.monotonic() > next_send:
                next_send = time.monotonic() + 0.2
                for sysid in self.kinds:
                    self.conn.mav.command_long_send(sysid, 1, m.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
                    self.conn.mav.command_long_send(sysid, 1, m.MAV_CMD_DO_SET_MODE, 0,
                                                    m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 6, 0, 0, 0, 0)
                    self.sent += 2


@pytest.mark.slow
def test_fly_gcs_sees_every_vehicle_and_cannot_steer_them(tmp_path):
    gcs_port = free_udp_block(1)
    gcs = GroundStation(gcs_port)
    gcs.start()
    base, client = free_udp_block(5), free_udp_block(5)
    out = tmp_path / "run"
    try:
        r = consdecaf("fly", "--policy", tiny_policy(tmp_path / "tiny.pt"), "--drones", 5, "--speedup", 5,
                      "--base-port", base, "--client-port", client, "--drop-every", 0, "--max-time", 6,
                      "--gcs", f"udpout:127.0.0.1:{gcs_port}", "--out", out, "--quiet", "--no-plot")
    finally:
        gcs.stop.set()
        gcs.join(5)
    assert r.returncode == 0, r.stderr + r.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert set(gcs.kinds) == {1, 2, 3, 4, 5}   # the simulator's system ids
    for kinds in gcs.kinds.values():
        assert {"HEARTBEAT", "GLOBAL_POSITION_INT"} <= kinds
    assert gcs.sent > 0 and summary["gcs"]["ignored_from_gcs"] > 0
    assert summary["gcs"]["frames_forwarded"] > 5 * 100
    # the land requests never reached a vehicle: nobody left OFFBOARD before the mission ended
    assert summary["failsafes"] == [] and summary["dropouts"] == [] and summary["drones_end"] == 5


def test_fly_gcs_bad_url(tmp_path):
    r = consdecaf("fly", "--policy", tiny_policy(tmp_path / "tiny.pt"), "--gcs", "tcp:127.0.0.1:14550",
                  "--out", tmp_path / "o", "--quiet")
    assert r.returncode == 2 and "udpout:HOST:PORT" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
