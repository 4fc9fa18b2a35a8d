"""Real clients against the simulator: MAVSDK-Python 4.x, MAVProxy, the examples, the child process."""

import asyncio
import contextlib
import math
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from sitl_sim import Simulator
from sitl_sim.testing import free_port_bases

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@contextlib.asynccontextmanager
async def mavsdk_drone(port: int):
    """A MAVSDK-Python ground station on ``udpin`` ``port``, and the first autopilot it finds."""
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://0.0.0.0:{port}")
        yield await mavsdk.first_autopilot(timeout_s=10)


def start_sim(n, speedup, **kw):
    vb, cb = free_port_bases(n)
    return Simulator(num_drones=n, speedup=speedup, vehicle_base=vb, client_base=cb,
                     bind_host="127.0.0.1", **kw).start()


@pytest.mark.slow
def test_mavsdk_two_drones_takeoff_offboard_acceleration_land():
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import AccelerationNed, OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

    sim = start_sim(2, speedup=4)

    async def one(i):
        async with mavsdk_drone(sim.client_base + i) as drone:
            assert drone is not None and await drone.get_system_id() == i + 1
            action, offboard, tel = ActionAsync(drone), OffboardAsync(drone), TelemetryAsync(drone)
            assert not await tel.armed()
            await action.arm()
            assert await _until(tel.armed)
            await action.takeoff()
            assert await _until(tel.in_air)
            assert await _until(lambda: _alt_above(tel, 2.0))
            start = (await tel.position_velocity_ned()).position
            await offboard.set_acceleration_ned(AccelerationNed(0.0, 0.5, 0.0))   # east
            await offboard.start()
            assert await _until(lambda: _mode_is(tel, FlightMode.OFFBOARD), timeout=5)
            await asyncio.sleep(1.5)
            pos = (await tel.position_velocity_ned()).position
            assert pos.east_m - start.east_m > 1.0 and abs(pos.north_m - start.north_m) < 0.5
            await action.land()
            assert await _until(lambda: _not(tel.in_air), timeout=40)
            assert await _until(lambda: _not(tel.armed), timeout=20)

    async def both():
        await asyncio.gather(one(0), one(1))

    try:
        asyncio.run(asyncio.wait_for(both(), 90))
    finally:
        sim.stop()


def _heading(sim):
    r = sim.physics.rot[0]
    return math.atan2(r[1, 0], r[0, 0])


@pytest.mark.slow
def test_mavsdk_body_velocity_attitude_and_manual_control():
    """MAVSDK's own calls: offboard set_velocity_body, set_attitude and set_velocity_ned, manual_control in POSCTL and
    ALTCTL. Rates are measured over the simulator's clock, not the wall's."""
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.manual_control import ManualControlAsync
    from mavsdk.asyncio.plugins.offboard import Attitude, OffboardAsync, VelocityBodyYawspeed, VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

    sim = start_sim(1, speedup=2)

    async def hold(seconds, each=None):
        """Sleep ``seconds`` of wall time (calling ``each`` every 50 ms); the simulated seconds
        that passed and the unwrapped heading turned."""
        t0, turned, last = sim.time, 0.0, _heading(sim)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if each is not None:
                await each()
            await asyncio.sleep(0.05)
            now = _heading(sim)
            turned += (now - last + math.pi) % (2 * math.pi) - math.pi
            last = now
        return sim.time - t0, turned

    def forward_speed():
        v, h = sim.physics.vel[0], _heading(sim)
        return v[0] * math.cos(h) + v[1] * math.sin(h)

    async def run():
        async with mavsdk_drone(sim.client_base) as drone:
            action, offboard, tel = ActionAsync(drone), OffboardAsync(drone), TelemetryAsync(drone)
            manual = ManualControlAsync(drone)
            await action.arm()
            await action.takeoff()
            assert await _until(lambda: _alt_above(tel, 2.0))

            await offboard.set_velocity_body(VelocityBodyYawspeed(1.0, 0.0, 0.0, 30.0))
            await offboard.start()
            assert await _until(lambda: _mode_is(tel, FlightMode.OFFBOARD), timeout=5)
            await hold(1.0)
            dt, turned = await hold(2.0)
            assert -35 < math.degrees(turned) / dt < -20          # 30°/s clockwise
            assert abs(forward_speed() - 1.0) < 0.25               # along its heading, wherever that is

            yaw_ned = math.degrees(math.pi / 2 - _heading(sim))
            z0, v0, t0 = sim.physics.pos[0, 2], forward_speed(), sim.time
            await offboard.set_attitude(Attitude(0.0, -10.0, yaw_ned, sim.params["MPC_THR_HOVER"]))
            await hold(1.0)
            accel = (forward_speed() - v0) / (sim.time - t0)
            assert 0.8 < accel < 2.2                               # g·tan(10°) = 1.7 m/s², less the tilting
            assert abs(sim.physics.pos[0, 2] - z0) < 0.5

            await offboard.set_velocity_ned(VelocityNedYaw(0.0, 1.0, 0.0, 90.0))   # 1 m/s east, facing east
            await hold(3.0)
            assert np.abs(sim.physics.vel[0] - [1.0, 0.0, 0.0]).max() < 0.2      # ENU: x is east
            assert abs(math.degrees(_heading(sim))) < 10                        # ENU heading 0 = east
            await offboard.stop()

            await manual.set_manual_control_input(0.0, 0.0, 0.5, 0.0)
            await manual.start_position_control()
            assert await _until(lambda: _mode_is(tel, FlightMode.POSCTL), timeout=5)
            await hold(4.0, lambda: manual.set_manual_control_input(1.0, 0.0, 0.5, 0.0))
            assert abs(forward_speed() - sim.params["MPC_VEL_MANUAL"]) < 0.4
            await hold(4.0, lambda: manual.set_manual_control_input(0.0, 0.0, 0.5, 0.0))
            assert np.abs(sim.physics.vel[0]).max() < 0.15          # centred: stopped and held

            await manual.start_altitude_control()
            assert await _until(lambda: _mode_is(tel, FlightMode.ALTCTL), timeout=5)
            z0 = sim.physics.pos[0, 2]
            await hold(1.5, lambda: manual.set_manual_control_input(0.0, 0.0, 0.5, 0.0))
            assert abs(sim.physics.pos[0, 2] - z0) < 0.1
            v0, t0 = forward_speed(), sim.time
            await hold(0.5, lambda: manual.set_manual_control_input(1.0, 0.0, 0.5, 0.0))
            assert (forward_speed() - v0) / (sim.time - t0) > 3.0    # tan(35°)·g = 6.9 m/s², from rest
            assert abs(sim.physics.pos[0, 2] - z0) < 0.3

    try:
        asyncio.run(asyncio.wait_for(run(), 120))
    finally:
        sim.stop()


async def _until(pred, timeout=20):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if await pred():
            return True
        await asyncio.sleep(0.05)
    return False


async def _alt_above(tel, alt):
    return -(await tel.position_velocity_ned()).position.down_m > alt - 0.2


async def _mode_is(tel, mode):
    return await tel.flight_mode() == mode


async def _not(fn):
    return not await fn()


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("mavproxy.py") is None, reason="MAVProxy not installed")
def test_mavproxy_detects_vehicle_mode_and_arming(tmp_path):
    sim = start_sim(1, speedup=2)
    try:
        sim.autopilot.arm(0, sim.physics.pos)
        p = subprocess.Popen(["mavproxy.py", "--master", f"udpin:127.0.0.1:{sim.client_base}",
                              "--non-interactive", "--state-basedir", str(tmp_path)],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        time.sleep(6)
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=20)
    finally:
        sim.stop()
    assert "Detected vehicle 1:1" in out
    assert "LOITER" in out
    assert "ARMED" in out


def _run_example(name, url_format, *extra, speedup, timeout=90):
    """Run ``examples/name`` against a one-drone simulator; ``url_format`` gets its client port."""
    sim = start_sim(1, speedup=speedup)
    try:
        return subprocess.run([sys.executable, os.path.join(ROOT, "examples", name),
                               "--connect", url_format.format(sim.client_base), *extra],
                              capture_output=True, text=True, timeout=timeout)
    finally:
        sim.stop()


def test_example_takeoff_land_pymavlink():
    r = _run_example("takeoff_land_pymavlink.py", "udpin:127.0.0.1:{}", "--hold", "0.2", speedup=10)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "landed and disarmed" in r.stdout


@pytest.mark.slow
def test_example_offboard_mavsdk():
    r = _run_example("offboard_mavsdk.py", "udpin://0.0.0.0:{}", "--seconds", "1", speedup=4)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "landed and disarmed" in r.stdout


def test_gcs_port_defaults_to_14550_like_px4_sitl_and_turns_off():
    import argparse

    from sitl_sim.cli import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert parser.parse_args([]).gcs_port == 14550
    assert parser.parse_args(["--gcs-port", "off"]).gcs_port is None
    assert parser.parse_args(["--gcs-port", "0"]).gcs_port is None
    assert parser.parse_args(["--gcs-port", "14551"]).gcs_port == 14551
    r = subprocess.run([sys.executable, "-m", "sitl_sim", "--gcs-port", "many"], capture_output=True, text=True,
                       cwd=ROOT, timeout=30)
    assert r.returncode == 2 and "--gcs-port" in r.stderr and "Traceback" not in r.stderr


def test_child_process_ready_line_gcs_stream_and_clean_stop():
    from pymavlink import mavutil

    vb, cb = free_port_bases(3)
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255)   # a ground station's port
    gcs_port = gcs.port.getsockname()[1]
    p = subprocess.Popen([sys.executable, "-m", "sitl_sim", "--drones", "3", "--speedup", "5",
                          "--base-port", str(vb), "--client-port", str(cb), "--status-period", "0",
                          "--gcs-port", str(gcs_port)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    lines = []
    while True:
        line = p.stdout.readline()
        assert line, p.stderr.read()
        lines.append(line)
        if line.startswith("ready:"):
            break
    assert sum(l.startswith("drone ") for l in lines) == 3
    assert lines[-1].rstrip().endswith("origin 47.3977420,8.5455940,488")   # what every agent takes as --origin
    assert f"UDP {vb + 2} -> 127.0.0.1:{cb + 2}" in "".join(lines)
    assert f"streams to 127.0.0.1:{gcs_port}" in "".join(lines)
    systems, end = set(), time.monotonic() + 20
    while systems != {1, 2, 3} and time.monotonic() < end:      # every vehicle, as PX4 multi-vehicle SITL
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
        if hb is not None:
            systems.add(hb.get_srcSystem())
    gcs.close()
    assert systems == {1, 2, 3}
    # The port is taken now: a second simulator fails with one line naming it.
    r = subprocess.run([sys.executable, "-m", "sitl_sim", "--base-port", str(vb)],
                       capture_output=True, text=True, cwd=ROOT, timeout=30)
    assert r.returncode == 2
    err = [l for l in r.stderr.splitlines() if l.strip()]
    assert err[-1].startswith("sitl_sim: error: UDP port") and "Traceback" not in r.stderr
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=15)
    assert p.returncode == 0 and "stopped" in out


@pytest.mark.slow
def test_mavsdk_mission_goto_orbit_geofence_rtl_and_parameters():
    """MAVSDK-Python 4's own plugins against one drone: upload a mission and fly it to the end,
    goto_location, do_orbit, a geofence upload and download, the RTL altitude parameter, RTL home
    and land, and an unknown parameter refused at once (PARAM_ERROR)."""
    import math

    import numpy as np
    from mavsdk.asyncio.plugins.action import ActionAsync, OrbitYawBehavior
    from mavsdk.asyncio.plugins.geofence import Circle, FenceType, GeofenceAsync, GeofenceData, Point, Polygon
    from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan
    from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

    sim = start_sim(1, speedup=4)
    track = []                                  # (mode, ENU position), sampled by the test
    nan = float("nan")

    def waypoint(lat, lon, alt):
        return MissionItem(lat, lon, alt, 2.0, False, nan, nan, MissionItem.CameraAction.NONE, nan, nan, 0.3,
                           nan, nan, MissionItem.VehicleAction.NONE)

    async def sample(until, timeout):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            st = sim.state()
            track.append((st["mode"][0], st["pos"][0].copy()))
            if await until():
                return True
            await asyncio.sleep(0.05)
        return False

    async def fly():
        async with mavsdk_drone(sim.client_base) as drone:
            action, mission, tel = ActionAsync(drone), MissionAsync(drone), TelemetryAsync(drone)
            home = await tel.home()
            while not math.isfinite(home.latitude_deg):
                await asyncio.sleep(0.2)
                home = await tel.home()
            lat0, lon0, amsl0 = home.latitude_deg, home.longitude_deg, home.absolute_altitude_m

            def at(east, north):
                lat, lon, _ = sim.origin.to_geodetic(np.array([[east, north, 0.0]]))
                return float(lat[0]), float(lon[0])

            # Geofence: a 30 m inclusion circle and a square inclusion polygon, read back raw.
            square = [Point(*at(e, n)) for e, n in [(-20, -20), (20, -20), (20, 20), (-20, 20)]]
            await GeofenceAsync(drone).upload_geofence(GeofenceData(
                [Polygon(square, FenceType.INCLUSION)], [Circle(Point(lat0, lon0), 30.0, FenceType.INCLUSION)]))
            raw = MissionRawAsync(drone)
            fence_items = await raw.download_geofence()
            assert len(fence_items) == 5 and bool(sim.autopilot.zones[0])

            wps = [(0.0, 4.0, 3.0), (3.0, 4.0, 3.0)]
            await mission.upload_mission(MissionPlan([waypoint(*at(e, n), a) for e, n, a in wps]))
            assert len(await raw.download_mission()) == len(sim.missions.plans[0][0])
            await action.arm()
            await mission.start_mission()
            assert await sample(mission.is_mission_finished, 60)
            progress = await mission.mission_progress()
            assert progress.current == progress.total == 2
            for e, n, a in wps:
                assert min(np.linalg.norm(p - [e, n, a]) for _, p in track) < 0.4

            # goto_location: PX4 holds there.
            lat, lon = at(-2.0, 2.0)
            await action.goto_location(lat, lon, amsl0 + 2.5, nan)
            near = lambda: _near(sim, [-2.0, 2.0, 2.5], 0.15)   # noqa: E731
            assert await sample(near, 30)
            assert await tel.flight_mode() == FlightMode.HOLD

            # do_orbit round (-2, 4) at 1 m/s: on a 2 m circle within a few seconds.
            lat, lon = at(-2.0, 4.0)
            await action.do_orbit(2.0, 1.0, OrbitYawBehavior.HOLD_FRONT_TO_CIRCLE_CENTER, lat, lon, amsl0 + 2.5)
            start = len(track)
            await sample(lambda: _false(), 8)
            radii = [np.hypot(p[0] + 2.0, p[1] - 4.0) for mode, p in track[start + 60:] if mode == "ORBIT"]
            assert len(radii) > 20 and abs(np.median(radii) - 2.0) < 0.2

            # RTL: the altitude parameter MAVSDK reads and sets, then home and land.
            assert await action.get_return_to_launch_altitude() == 60.0
            await action.set_return_to_launch_altitude(4.0)
            assert sim.params["RTL_RETURN_ALT"] == 4.0
            await action.return_to_launch()
            start = len(track)
            assert await sample(lambda: _not(tel.armed), 60)
            rtl = np.array([p for mode, p in track[start:] if mode == "AUTO.RTL"])
            assert 3.8 < rtl[:, 2].max() < 4.3 and np.hypot(*rtl[-1, :2]) < 0.2

            # A parameter the vehicle does not have: refused at once, not after a timeout.
            from mavsdk.plugins.param import ParamResult
            try:
                await ParamAsync(drone).get_param_float("NO_SUCH_PARAM")
                raise AssertionError("an unknown parameter was read")
            except Exception as exc:
                assert getattr(exc, "result", None) == ParamResult.DOES_NOT_EXIST, exc

    try:
        asyncio.run(asyncio.wait_for(fly(), 240))
    finally:
        sim.stop()


def _near(sim, enu, tol):
    async def check():
        import numpy as np
        return bool(np.linalg.norm(sim.state()["pos"][0] - enu) < tol)
    return check()


async def _false():
    return False


class _Console:
    """A MAVProxy process driven through its console (stdin), its output read line by line."""

    def __init__(self, args):
        import threading

        self.lines = []
        self.p = subprocess.Popen(["mavproxy.py", *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True, bufsize=1)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))

    def send(self, command):
        self.p.stdin.write(command + "\n")
        self.p.stdin.flush()

    def wait_for(self, text, timeout=30.0, since=0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(text in line for line in self.lines[since:]):
                return True
            time.sleep(0.05)
        return False

    def close(self):
        try:
            self.send("exit")
            self.p.wait(timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            self.p.kill()
            self.p.wait()


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("mavproxy.py") is None, reason="MAVProxy not installed")
def test_mavproxy_wp_load_list_auto_and_rtl(tmp_path):
    """MAVProxy, ArduPilot's ground station, on the ArduPilot flavour: `wp load` uploads a QGC WPL
    file (item 0 home), `wp list` reads it back, `mode auto` flies it, `mode rtl` brings the drone
    home and lands it. (MAVProxy's `mode NAME` fails on PX4 vehicles in MAVProxy itself: pymavlink's
    PX4 mode table holds tuples, which its set_mode cannot send.)"""
    import numpy as np

    sim = start_sim(1, speedup=4, autopilot="ardupilot")
    lat, lon, _ = sim.origin.to_geodetic(np.array([[0.0, 0.0, 0.0], [0.0, 4.0, 0.0], [3.0, 4.0, 0.0]]))
    plan = tmp_path / "mission.txt"
    plan.write_text("QGC WPL 110\n"
                    f"0\t1\t0\t16\t0\t0\t0\t0\t{lat[0]:.7f}\t{lon[0]:.7f}\t{sim.origin.alt}\t1\n"
                    "1\t0\t3\t22\t0\t0\t0\t0\t0\t0\t3.0\t1\n"
                    f"2\t0\t3\t16\t0\t0.3\t0\t0\t{lat[1]:.7f}\t{lon[1]:.7f}\t3.0\t1\n"
                    f"3\t0\t3\t16\t30\t0.3\t0\t0\t{lat[2]:.7f}\t{lon[2]:.7f}\t3.0\t1\n")
    console = _Console(["--master", f"udpin:127.0.0.1:{sim.client_base}", "--state-basedir", str(tmp_path)])
    try:
        assert console.wait_for("online system 1"), "\n".join(console.lines)
        console.send(f"wp load {plan}")
        assert console.wait_for("Got MISSION_ACK: TYPE_MISSION: ACCEPTED"), "\n".join(console.lines)
        assert [it.command for it in sim.missions.plans[0][0]] == [16, 22, 16, 16]
        mark = len(console.lines)
        console.send("wp list")
        assert console.wait_for("Saved 4 waypoints", since=mark), "\n".join(console.lines[mark:])
        listed = [line for line in console.lines[mark:] if line.startswith(("16 ", "22 "))]
        assert [line.split()[0] for line in listed] == ["16", "22", "16", "16"]
        console.send("arm throttle")
        assert console.wait_for("ARMED")
        console.send("mode auto")
        end = time.monotonic() + 60
        while time.monotonic() < end and np.linalg.norm(sim.state()["pos"][0] - [3.0, 4.0, 3.0]) > 0.3:
            time.sleep(0.05)
        assert sim.state()["mode"][0] == "AUTO", "\n".join(console.lines)   # holding 30 s at the last waypoint
        console.send("mode rtl")
        end = time.monotonic() + 60
        while time.monotonic() < end and sim.state()["armed"][0]:
            time.sleep(0.1)
        st = sim.state()
        assert st["mode"][0] == "RTL" and st["landed"][0] and np.hypot(*st["pos"][0][:2]) < 0.2
        assert console.wait_for("AP: Flight mode RTL", timeout=1)       # the STATUSTEXT, shown by MAVProxy
    finally:
        console.close()
        sim.stop()


@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_mavsdk_reads_and_sets_integer_parameters(autopilot):
    """MAVSDK decodes a parameter by its type and the autopilot's encoding: ArduPilot's RTL
    altitude is the integer RTL_ALT in cm (MAVSDK's action plugin refused a REAL32 one with
    PARAMETER_ERROR), PX4's GF_ACTION an INT32 sent bytewise."""
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.param import ParamAsync

    sim = start_sim(1, speedup=4, autopilot=autopilot)
    name, default, new = ("FENCE_ACTION", 1, 2) if autopilot == "ardupilot" else ("GF_ACTION", 2, 3)

    async def go():
        async with mavsdk_drone(sim.client_base) as drone:
            param = ParamAsync(drone)
            assert await param.get_param_int(name) == default
            await param.set_param_int(name, new)
            assert sim.params[name] == new
            if autopilot == "ardupilot":
                action = ActionAsync(drone)
                assert await action.get_return_to_launch_altitude() == 15.0
                await action.set_return_to_launch_altitude(20.0)
                assert sim.params["RTL_ALT"] == 2000.0
                assert await param.get_param_float("GUID_TIMEOUT") == 3.0

    try:
        asyncio.run(asyncio.wait_for(go(), 120))
    finally:
        sim.stop()
