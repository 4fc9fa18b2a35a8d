"""Real clients against the simulator: MAVSDK-Python 4.x, MAVProxy, the examples, the child process."""

import asyncio
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from sitl_sim import Simulator
from sitl_sim.testing import free_port_bases

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def start_sim(n, speedup, **kw):
    vb, cb = free_port_bases(n)
    return Simulator(num_drones=n, speedup=speedup, vehicle_base=vb, client_base=cb,
                     bind_host="127.0.0.1", **kw).start()


@pytest.mark.slow
def test_mavsdk_two_drones_takeoff_offboard_acceleration_land():
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import AccelerationNed, OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

    sim = start_sim(2, speedup=4)

    async def until(pred, timeout=20):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if await pred():
                return True
            await asyncio.sleep(0.05)
        return False

    async def one(i):
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as mavsdk:
            await mavsdk.add_any_connection(f"udpin://0.0.0.0:{sim.client_base + i}")
            drone = await mavsdk.first_autopilot(timeout_s=10)
            assert drone is not None and await drone.get_system_id() == i + 1
            action, offboard, tel = ActionAsync(drone), OffboardAsync(drone), TelemetryAsync(drone)
            assert not await tel.armed()
            await action.arm()
            assert await until(tel.armed)
            await action.takeoff()
            assert await until(tel.in_air)
            assert await until(lambda: _alt_above(tel, 2.0))
            start = (await tel.position_velocity_ned()).position
            await offboard.set_acceleration_ned(AccelerationNed(0.0, 0.5, 0.0))   # east
            await offboard.start()
            assert await until(lambda: _mode_is(tel, FlightMode.OFFBOARD), timeout=5)
            await asyncio.sleep(1.5)
            pos = (await tel.position_velocity_ned()).position
            assert pos.east_m - start.east_m > 1.0 and abs(pos.north_m - start.north_m) < 0.5
            await action.land()
            assert await until(lambda: _not(tel.in_air), timeout=40)
            assert await until(lambda: _not(tel.armed), timeout=20)

    async def both():
        await asyncio.gather(one(0), one(1))

    try:
        asyncio.run(asyncio.wait_for(both(), 90))
    finally:
        sim.stop()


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


def test_child_process_ready_line_and_clean_stop():
    vb, cb = free_port_bases(3)
    p = subprocess.Popen([sys.executable, "-m", "sitl_sim", "--drones", "3", "--speedup", "5",
                          "--base-port", str(vb), "--client-port", str(cb), "--status-period", "0"],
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
    # The port is taken now: a second simulator fails with one line naming it.
    r = subprocess.run([sys.executable, "-m", "sitl_sim", "--base-port", str(vb)],
                       capture_output=True, text=True, cwd=ROOT, timeout=30)
    assert r.returncode == 2
    err = [l for l in r.stderr.splitlines() if l.strip()]
    assert err[-1].startswith("sitl_sim: error: UDP port") and "Traceback" not in r.stderr
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=15)
    assert p.returncode == 0 and "stopped" in out
