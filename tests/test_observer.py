"""``consdecaf observe`` and the roll call of a swarm spread over processes (docs/fleet.md), in
pieces: a real mosquitto for the roll call and the link watch, scripted MAVLink vehicles on a real
UDP socket for the observer's record (the end-to-end flight is tests/test_fleet_processes.py)."""

from __future__ import annotations

import asyncio
import socket

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from bridge.fleet import MissionConfig
from bridge.flavours import PX4, px4_mode
from bridge.frames import PX4_DEFAULT_ORIGIN, GeodeticOrigin
from bridge.link import LinkError
from bridge.link.mqtt import BrokerConfig
from bridge.link.packet import Packet
from bridge.link.rollcall import roll_call
from bridge.link.watch import LinkWatch
from bridge.observer import GcsStream, Observer
from bridge_helpers import Broker, free_udp_block

KEY = bytes(range(32))
ORIGIN = GeodeticOrigin(*PX4_DEFAULT_ORIGIN)


def _state(k):
    return lambda: Packet(k, 0, 1.0, np.array([k, 0.0, 2.0]), np.zeros(3), None)


def test_roll_call_waits_for_every_drone_then_all_hand_over_and_the_watch_sees_it(tmp_path):
    """Drones 0 and 1 hold until 2, started later, is up; a forged (unsigned) announcement of a
    fourth drone counts for no one; a swarm that never completes fails in one line."""
    broker = Broker(tmp_path).start()
    config = BrokerConfig.from_url(broker.url)

    async def main():
        watch = LinkWatch(config, KEY)
        seen = []
        watch.on_ready = seen.append
        await watch.start()
        early = [asyncio.create_task(roll_call(config, k, 3, _state(k), KEY, timeout_s=20)) for k in (0, 1)]
        await asyncio.sleep(1.0)
        assert not any(t.done() for t in early)   # two of three: they wait
        import aiomqtt
        async with aiomqtt.Client("127.0.0.1", broker.port) as rogue:   # no key: not one of the swarm
            await rogue.publish("test/ready/2", Packet(2, 0, 1.0, np.zeros(3), np.zeros(3), None).encode())
            await asyncio.sleep(0.5)
            assert not any(t.done() for t in early)
        late = await roll_call(config, 2, 3, _state(2), KEY, timeout_s=20)
        heard = [await asyncio.wait_for(t, 5) for t in early] + [late]
        alone = BrokerConfig.from_url(broker.url.replace("/test", "/alone"))
        with pytest.raises(LinkError, match=r"roll call: 1 of 4 drones ready on alone/ready/\+ within 1 s \(heard 5\)"):
            await roll_call(alone, 5, 4, _state(5), KEY, timeout_s=1.0)
        await watch.close()
        return heard, seen, dict(watch.rejected)

    try:
        heard, seen, rejected = asyncio.run(main())
    finally:
        broker.stop()
    assert heard == [{0, 1, 2}] * 3
    assert sorted(seen) == [0, 1, 2] and rejected["unsigned"] == 1


def test_two_bridged_brokers_carry_the_roll_call_and_the_range_relay(tmp_path):
    """One mosquitto per site, bridged (``topic swarm1/# both``): drone 0 on broker A with the
    relay, drone 1 on broker B. The roll call completes on both sides and each drone hears the
    other through the relay across the bridge."""
    from bridge.link import ChannelModel
    from bridge.link.mqtt import MqttEndpoint
    from bridge.link.relay import start_relay, stop_relay

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = Broker(tmp_path / "a").start()
    b = None
    try:
        b = Broker(tmp_path / "b", extra=["connection site-a", f"address 127.0.0.1:{a.port}",
                                          "topic swarm1/# both 0"]).start()
        site = {0: BrokerConfig.from_url(f"mqtt://127.0.0.1:{a.port}/swarm1"),
                1: BrokerConfig.from_url(f"mqtt://127.0.0.1:{b.port}/swarm1")}

        async def main():
            relay = await start_relay(site[0], ChannelModel(range_m=3.0), key=KEY)
            eps = [MqttEndpoint(site[k], k, KEY) for k in (0, 1)]
            for ep in eps:
                await ep.start()
            try:
                heard = await asyncio.gather(*(roll_call(site[k], k, 2, _state(k), KEY, timeout_s=20) for k in (0, 1)))
                loop = asyncio.get_running_loop()
                deadline = loop.time() + 20
                while not all(ep.neighbours(1.0) for ep in eps):
                    assert loop.time() < deadline, "the drones never heard each other across the bridge"
                    for k, ep in enumerate(eps):
                        ep.publish(Packet(k, 0, ep.clock(), np.array([float(k), 0.0, 2.0]), np.zeros(3), None))
                    await asyncio.sleep(0.1)
                return heard, [[p.sender for p, _ in ep.neighbours(1.0)] for ep in eps]
            finally:
                for ep in eps:
                    await ep.close()
                await stop_relay(relay)

        heard, neighbours = asyncio.run(main())
    finally:
        if b is not None:
            b.stop()
        a.stop()
    assert heard == [{0, 1}, {0, 1}] and neighbours == [[1], [0]]


class ScriptedVehicles:
    """``n`` PX4-like vehicles (system ids 1..n) streaming to one UDP port, as a simulator's GCS
    stream does, on a clock of their own: ``step()`` advances it by one 30 Hz sample."""

    def __init__(self, n: int, port: int, xy):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.port, self.t, self.xy = port, 0.0, np.asarray(xy, float)
        self.mav = [mavlink.MAVLink(None, srcSystem=k + 1, srcComponent=1) for k in range(n)]
        self.mode = [px4_mode(*PX4.offboard)] * n
        self.silent: set[int] = set()
        self.received = 0

    def step(self) -> None:
        self.t = round(self.t + 1 / 30, 6)
        ms = int(round(self.t * 1000))
        for k, mav in enumerate(self.mav):
            if k in self.silent:
                continue
            frames = []
            lat, lon, alt = ORIGIN.to_geodetic([*self.xy[k], 2.0])
            frames.append(mavlink.MAVLink_global_position_int_message(ms, int(round(float(lat) * 1e7)),
                          int(round(float(lon) * 1e7)), int(round(float(alt) * 1e3)), 2000, 0, 0, 0, 0).pack(mav))
            if ms % 1000 < 34:   # 1 Hz heartbeats
                frames.append(mavlink.MAVLink_heartbeat_message(
                    mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                    mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
                    self.mode[k], mavlink.MAV_STATE_ACTIVE, 3).pack(mav))
            self.sock.sendto(b"".join(frames), ("127.0.0.1", self.port))


def test_observer_records_drop_outs_a_lost_drone_and_the_end_from_telemetry_alone(tmp_path):
    """Three vehicles in OFFBOARD: drone 2 lands at t = 5 s (a drop-out), drone 1's telemetry stops
    at 8 s (lost), drone 0 lands at 11 s (the end of the mission, not a drop-out). Without a link
    the hand-over is when all were seen in OFFBOARD, plus the agents' settle second."""
    port = free_udp_block(1)
    vehicles = ScriptedVehicles(3, port, [(0.0, 0.0), (1.0, 0.0), (0.6, 0.8)])
    land = px4_mode(*PX4.land_mode)

    async def main():
        stream = GcsStream([f"udpin:127.0.0.1:{port}"], 3, ORIGIN, tlog_dir=tmp_path)
        observer = Observer(stream, MissionConfig(), (0.0, 10.0), 0.1)
        task = asyncio.create_task(observer.run(wait_s=20))
        while not task.done():
            vehicles.step()
            if vehicles.t >= 5.0:
                vehicles.mode[2] = land
            if vehicles.t >= 8.0:
                vehicles.silent.add(1)
            if vehicles.t >= 11.0:
                vehicles.mode[0] = land
            assert vehicles.t < 60.0, "the observer never ended"
            await asyncio.sleep(0.002)
        return task.result(), observer

    summary, observer = asyncio.run(main())
    t0 = observer.t0
    assert summary["handover"] == "offboard" and 1.0 <= t0 <= 2.1 and summary["outcome"] == "completed"
    assert [(d["drone"], d["reason"]) for d in summary["dropouts"]] == [(2, "dropped"), (1, "lost")]
    at = [d["t"] + t0 for d in summary["dropouts"]]
    assert 5.0 <= at[0] <= 6.05 and 7.9 <= at[1] <= 8.05   # the heartbeat after the landing; the last sample
    assert summary["drones_end"] == 1 and 10.9 - t0 <= summary["flight_time_s"] <= 12.1 - t0
    assert summary["closest_pair"]["drones"] == [1, 2] and summary["min_separation_m"] == pytest.approx(0.894, abs=0.01)
    assert summary["other_systems"] == [] and summary["frames"] > 600
    assert (tmp_path / "drone2.tlog").stat().st_size > 0
