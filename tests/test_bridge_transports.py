"""Every MAVLink link the bridge knows (``bridge.transport``): URL forms, TCP both ways with a
reconnect, serial through a pseudo-terminal pair, and the stream requests ArduCopter needs.

Real sockets, a real pty and real pymavlink frames on the other end: the simulator (``sitl_sim``
served on TCP like ArduPilot SITL) or :class:`MavlinkResponder`, a tiny ArduCopter-like vehicle
that streams nothing until asked."""

from __future__ import annotations

import asyncio
import os
import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from bridge.frames import GeodeticOrigin
from bridge.transport import Address, parse_url
from bridge.vehicle import MavlinkVehicle, VehicleError

from bridge_helpers import MavlinkResponder, free_port, free_tcp_block, free_udp_block

ORIGIN = GeodeticOrigin(47.3977, 8.5456, 488.0)


@pytest.mark.parametrize("url, address", [
    ("udpin:0.0.0.0:14540", Address("udpin", "0.0.0.0", 14540)),
    ("udpin://0.0.0.0:14540", Address("udpin", "0.0.0.0", 14540)),
    ("udp://:14540", Address("udpin", "0.0.0.0", 14540)),
    ("udp:127.0.0.1:14540", Address("udpin", "127.0.0.1", 14540)),
    ("udpout:10.0.0.2:14580", Address("udpout", "10.0.0.2", 14580)),
    ("tcp:127.0.0.1:5760", Address("tcp", "127.0.0.1", 5760)),
    ("tcpout://127.0.0.1:5760", Address("tcp", "127.0.0.1", 5760)),
    ("tcpin:0.0.0.0:5770", Address("tcpin", "0.0.0.0", 5770)),
    ("/dev/ttyUSB0,57600", Address("serial", device="/dev/ttyUSB0", baud=57600)),
    ("/dev/ttyACM0", Address("serial", device="/dev/ttyACM0", baud=57600)),
    ("serial:///dev/ttyUSB0:921600", Address("serial", device="/dev/ttyUSB0", baud=921600)),
    ("serial:/dev/ttyUSB0:115200", Address("serial", device="/dev/ttyUSB0", baud=115200)),
])
def test_url_forms(url, address):
    assert parse_url(url) == address


def test_mavsdk_urls():
    assert parse_url("tcp:127.0.0.1:5760").mavsdk_url == "tcpout://127.0.0.1:5760"
    assert parse_url("tcpin:0.0.0.0:5760").mavsdk_url == "tcpin://0.0.0.0:5760"
    assert parse_url("/dev/ttyUSB0,57600").mavsdk_url == "serial:///dev/ttyUSB0:57600"
    assert parse_url("udpin:0.0.0.0:14540").mavsdk_url == "udpin://0.0.0.0:14540"


@pytest.mark.parametrize("url", ["tcp:nowhere", "udpin:0.0.0.0:0", "http://x:1", "5760", "tcp:host:port",
                                 "/dev/ttyUSB0,fast"])
def test_bad_url_names_the_accepted_forms(url):
    with pytest.raises(VehicleError) as info:
        MavlinkVehicle(url, ORIGIN)
    text = str(info.value)
    assert "\n" not in text and repr(url) in text
    if not url.startswith("/"):
        for form in ("udpin:HOST:PORT", "udpout:HOST:PORT", "tcp:HOST:PORT", "tcpin:HOST:PORT", "DEVICE[,BAUD]"):
            assert form in text


def _ask(vehicle: MavlinkVehicle, timeout: float = 5.0) -> int:
    """One real command round trip (a harmless one: GET_MESSAGE_INTERVAL of HEARTBEAT)."""
    return vehicle.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, (mavlink.MAVLINK_MSG_ID_HEARTBEAT,))


def test_tcp_to_the_simulator_and_reconnect_after_a_drop():
    """``tcp:`` to the simulator served like ArduPilot SITL; the simulator restarts on the same port
    (the connection drops, then is refused for a while): the vehicle reconnects by itself."""
    from sitl_sim import Simulator

    base = free_tcp_block(2)

    def start():
        return Simulator(num_drones=2, speedup=4, autopilot="ardupilot", tcp_base=base,
                         bind_host="127.0.0.1").start()

    async def main():
        sim = start()
        v = MavlinkVehicle(f"tcp:127.0.0.1:{base + 10}", ORIGIN)   # drone 1: system id 2
        try:
            await v.wait_ready(10)
            assert v.sysid == 2 and v.flavour.name == "ardupilot"
            assert await _ask(v) == mavlink.MAV_RESULT_ACCEPTED
            assert v.transport.connections == 1 and v.bad_frames == 0
            sim.stop()                                   # the link drops ...
            await asyncio.sleep(0.5)
            assert v.transport.link is None and v.transport.problem
            stale = v.telemetry.last_wall
            sim = start()                                # ... and the vehicle comes back
            for _ in range(200):
                if v.telemetry.last_wall > stale:
                    break
                await asyncio.sleep(0.05)
            assert v.telemetry.last_wall > stale, v.transport.problem
            assert v.transport.connections == 2
            assert await _ask(v) == mavlink.MAV_RESULT_ACCEPTED
        finally:
            v.close()
            sim.stop()

    asyncio.run(main())


def test_tcp_unreachable_is_one_clear_line():
    port = free_port()
    v = MavlinkVehicle(f"tcp:127.0.0.1:{port}", ORIGIN)

    async def main():
        try:
            await v.wait_ready(1)
        finally:
            v.close()

    with pytest.raises(VehicleError) as info:
        asyncio.run(main())
    assert "no MAVLink heartbeat" in str(info.value) and "cannot connect" in str(info.value)


def _responder_on_socket(sock: socket.socket, **kw) -> MavlinkResponder:
    return MavlinkResponder(sock.recv, sock.sendall, sock.fileno, **kw)


def test_tcpin_listens_and_asks_for_the_streams():
    """``tcpin:``: the vehicle connects to the bridge; it streams nothing until asked (ArduCopter's
    defaults) and writes every frame in two pieces: the stream parser must keep partial frames."""
    port = free_port()
    v = MavlinkVehicle(f"tcpin:127.0.0.1:{port}", None, position_rate_hz=25)

    async def main():
        await v.open()
        sock = await asyncio.to_thread(socket.create_connection, ("127.0.0.1", port), 5)
        responder = _responder_on_socket(sock)
        try:
            home = await v.home(10)
            v.origin = GeodeticOrigin(*home)
            await v.wait_ready(10)
            assert await _ask(v) == mavlink.MAV_RESULT_ACCEPTED
            return home, responder
        finally:
            v.close()
            responder.close()
            sock.close()

    home, responder = asyncio.run(main())
    assert home == pytest.approx((47.3977, 8.5456, 488.0), abs=1e-6)   # alt less relative_alt
    assert ("SET_MESSAGE_INTERVAL", mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 40000.0) in responder.requests
    assert ("SET_MESSAGE_INTERVAL", mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 500000.0) in responder.requests
    assert not any(r[0] == "REQUEST_DATA_STREAM" for r in responder.requests)
    assert v.bad_frames == 0


def _pty_vehicle(**responder_kw):
    """A pty pair: the responder on the master side, the bridge opens the slave as a serial port."""
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)   # as a serial port is: no echo, no CR/LF translation of bytes sent before the bridge opens it
    name = os.ttyname(slave)
    responder = MavlinkResponder(lambda n: os.read(master, n), lambda b: os.write(master, b), lambda: master,
                                 **responder_kw)
    return name, master, slave, responder


def test_serial_pty_heartbeat_position_and_command_ack():
    name, master, slave, responder = _pty_vehicle()
    v = MavlinkVehicle(f"{name},115200", ORIGIN)

    async def main():
        try:
            await v.wait_ready(10)
            assert v.flavour.name == "ardupilot" and v.sysid == 1
            assert await _ask(v) == mavlink.MAV_RESULT_ACCEPTED
            return v.telemetry.position.copy()
        finally:
            v.close()

    try:
        position = asyncio.run(main())
    finally:
        responder.close()
        os.close(master)
        os.close(slave)
    assert position[2] == pytest.approx(2.0, abs=0.01)   # 490 m AMSL against the origin's 488 m
    assert mavlink.MAV_CMD_GET_MESSAGE_INTERVAL in responder.commands
    assert v.bad_frames <= 1   # opening the port mid-frame (pyserial flushes what was queued) cuts one


def test_refused_message_interval_falls_back_to_request_data_stream():
    name, master, slave, responder = _pty_vehicle(interval_result=mavlink.MAV_RESULT_UNSUPPORTED)
    v = MavlinkVehicle(name, ORIGIN)

    async def main():
        try:
            await v.wait_ready(10)
        finally:
            v.close()

    try:
        asyncio.run(main())
    finally:
        responder.close()
        os.close(master)
        os.close(slave)
    assert ("REQUEST_DATA_STREAM", mavlink.MAV_DATA_STREAM_POSITION, 30) in responder.requests
    assert "MAV_RESULT_UNSUPPORTED" in v.stream_request and "REQUEST_DATA_STREAM" in v.stream_request


def test_silent_vehicle_says_what_is_missing():
    """A heartbeat but never a position, whatever is asked: the error names the message, the
    rate asked for and the answer, and where to look."""
    name, master, slave, responder = _pty_vehicle(interval_result=mavlink.MAV_RESULT_DENIED, streams=False)
    v = MavlinkVehicle(name, ORIGIN)

    async def main():
        try:
            await v.wait_ready(3)
        finally:
            v.close()

    try:
        with pytest.raises(VehicleError) as info:
            asyncio.run(main())
    finally:
        responder.close()
        os.close(master)
        os.close(slave)
    text = str(info.value)
    assert "heartbeat but no GLOBAL_POSITION_INT within 3 s after requesting it at 30 Hz" in text
    assert "MAV_RESULT_DENIED" in text and "SRx_POSITION" in text


def test_missing_serial_device_is_one_clear_line():
    v = MavlinkVehicle("/dev/does-not-exist-mavlink,57600", ORIGIN)
    with pytest.raises(VehicleError) as info:
        asyncio.run(v.open())
    assert "cannot open serial port /dev/does-not-exist-mavlink at 57600 baud" in str(info.value)


@pytest.mark.parametrize("tapped", [False, True])
def test_streams_the_controller_does_not_read_are_turned_off(tapped):
    """After the stream request the vehicle turns off (SET_MESSAGE_INTERVAL -1) what it saw
    streaming and does not read: the simulator's 30 Hz ATTITUDE and LOCAL_POSITION_NED stop,
    GLOBAL_POSITION_INT goes on. Not while a ground station gets the frames (``frame_taps``)."""
    from sitl_sim import Simulator

    vehicle_base, client_base = free_udp_block(1), free_udp_block(1)
    sim = Simulator(num_drones=1, speedup=4, vehicle_base=vehicle_base, client_base=client_base,
                    bind_host="127.0.0.1").start()
    v = MavlinkVehicle(f"udpin:127.0.0.1:{client_base}", ORIGIN)
    v.stream_watch_s = 0.3
    if tapped:
        v.frame_taps.append(lambda frame: None)

    async def main():
        try:
            await v.wait_ready(10)
            await asyncio.wait_for(v._streams, 10)
            await asyncio.sleep(0.3)   # what the simulator had queued before it took the last request
            v._seen_ids.clear()
            await asyncio.sleep(0.5)
            return set(v._seen_ids)
        finally:
            v.close()

    try:
        seen = asyncio.run(main())
    finally:
        sim.stop()
    assert mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT in seen
    streamed = {mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED}
    if tapped:
        assert streamed <= seen and v.streams_off == []
    else:
        assert not streamed & seen, (v.streams_off, v.stream_request)
        assert {"ATTITUDE", "LOCAL_POSITION_NED"} <= set(v.streams_off)
        assert "GLOBAL_POSITION_INT" not in v.streams_off and "HEARTBEAT" not in v.streams_off


def test_udp_arrival_time_counts_the_wait_in_the_socket():
    """A datagram that waited in the socket while the loop was busy arrives (``rx``) when the
    kernel took it, not when it was read: a controller's latency counts that wait."""
    from bridge.transport import UdpTransport

    got = []

    class Receiver:
        def data_received(self, data, notify=True, rx=None):
            got.append((rx, time.perf_counter()))
            return True

        def frame_boundary(self):
            pass

        def notify_position(self):
            pass

    port = free_port(socket.SOCK_DGRAM)

    async def main():
        t = UdpTransport(Address("udpin", "127.0.0.1", port), Receiver())
        await t.open()
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.sendto(b"x", ("127.0.0.1", port))
                sent = time.perf_counter()
                time.sleep(0.05)          # the loop is busy: the datagram waits
                await asyncio.sleep(0.05)
            return t.stamped, sent
        finally:
            t.close()

    stamped, sent = asyncio.run(main())
    if not stamped:
        pytest.skip("no kernel receive time stamps on this platform (SO_TIMESTAMPNS)")
    (rx, read), = got
    assert rx is not None and rx <= sent + 0.005   # (clock conversion: microseconds)
    assert read - rx > 0.04                         # the 50 ms it waited, whatever the machine's load
