"""Never fly away, end to end: real simulator processes, real MAVLink, a loaded CPU, a stalled
controller process, a policy that flies straight out.

* lockstep: the default mission flown on a quiet and on a loaded machine gives the same flight;
* free-running on a machine that cannot keep up: every drone whose decisions come late brakes and
  holds, and no drone ever leaves the fence (read back from the MAVLink logs; close approaches
  are not ruled out there, see docs/safety.md, "What is left");
* a runaway policy is stopped at the bridge's fence (PX4 and ArduPilot flavours), and at the
  simulator's own fence (set over MAVLink PARAM_SET) when the bridge's is off;
* a controller process stopped with SIGSTOP for 3 s ends in hold, not in a fly-away, with
  acceleration and with velocity setpoints.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from bridge.fence import Fence
from bridge.frames import PX4_DEFAULT_ORIGIN, GeodeticOrigin
from bridge.tracks import beyond_fence, closest_pair, longest_silence, track, tracks

from bridge_helpers import MOSQUITTO, consdecaf, free_udp_block

ROOT = Path(__file__).resolve().parent.parent
MISSION = ("--drones", 6, "--drop-every", 60, "--drop-floor", 5, "--max-time", 15, "--seed", 1)


@contextmanager
def cpu_hog(processes: int = 2):
    """Busy processes at normal priority, as another program compiling beside the flight."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(processes)]
    try:
        yield
    finally:
        for h in hogs:
            h.kill()
            h.wait()


def _fly(tmp_path, name, *extra, timeout=420):
    base, client = free_udp_block(8), free_udp_block(8)
    out = tmp_path / name
    r = consdecaf("fly", *MISSION, "--speedup", 5, "--out", out, "--base-port", base, "--client-port", client,
                  "--quiet", "--no-plot", *extra, timeout=timeout)
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else None
    return r, summary, out


def _tracks(out: Path) -> list[dict]:
    """Every position each drone reported (ENU, shared frame), from its MAVLink log."""
    return tracks(out, GeodeticOrigin(*PX4_DEFAULT_ORIGIN))


def _outside(out: Path, fence: dict) -> float:
    """How far (m) the farthest drone ever got beyond the fence's circle (negative: inside)."""
    return beyond_fence(_tracks(out), fence)


@pytest.mark.slow
def test_lockstep_flight_is_the_same_on_a_loaded_machine(tmp_path):
    r, quiet, _ = _fly(tmp_path, "quiet")
    assert r.returncode == 0, r.stderr + r.stdout
    with cpu_hog():
        r, loaded, _ = _fly(tmp_path, "loaded", "--inject-decision-delay", 0.02)
    assert r.returncode == 0, r.stderr + r.stdout
    for s in (quiet, loaded):
        assert s["lockstep"] and s["formed"] and s["collisions"] == 0
        assert s["missed_deadlines"] == 0 and s["late_decisions_braked"] == 0 and not s["failsafes"]
    # the same drop-outs at the same instants, the same outcome
    assert [(d["t"], d["drone"]) for d in quiet["dropouts"]] == [(d["t"], d["drone"]) for d in loaded["dropouts"]]
    assert abs(quiet["time_to_form_s"] - loaded["time_to_form_s"]) <= 1.0
    assert abs(quiet["final_hd_m"] - loaded["final_hd_m"]) <= 0.1
    assert quiet["arrived"] == loaded["arrived"]


@pytest.mark.slow
def test_free_running_on_an_overloaded_machine_holds_late_drones_inside_the_fence(tmp_path):
    with cpu_hog():
        r, s, out = _fly(tmp_path, "overload", "--realtime", "--force", "--inject-decision-delay", 0.03)
    assert "failsafe (" in r.stdout, r.stdout + r.stderr
    assert s is not None and not s["lockstep"] and s["failsafes"]
    # the controller's deadline failsafe, or the autopilot's own offboard-loss hold (a controller so
    # late that PX4's COM_OF_LOSS_T ran out first): either way the drone is held, then landed
    assert {f["reason"] for f in s["failsafes"]} <= {"deadline", "mode"}
    assert all(d["alive_after"] >= 5 for d in s["dropouts"] if d["reason"] == "dropped")   # the floor holds
    # Not asserted: no close approach. A controller loop that stalls for longer than a period
    # cannot brake; its vehicle flies on the last setpoint until COM_OF_LOSS_T, and the others stop
    # seeing it after 0.5 s. On PX4 neither acceleration nor velocity setpoints kept the closest
    # pair above delta_safe in every run (docs/results/safety/setpoint_type). It is printed.
    all_tracks = _tracks(out)
    print("closest pair in the air (m):", round(closest_pair(all_tracks, above=0.5)[0], 3),
          "longest vehicle s without a setpoint:", round(max(longest_silence(t)[1] for t in out.glob("drone*.tlog")), 3))
    assert beyond_fence(all_tracks, s["fence"]) < 0.0


@pytest.mark.slow
def test_free_running_refuses_a_speedup_the_machine_cannot_keep(tmp_path):
    r, _, _ = _fly(tmp_path, "refused", "--realtime", "--inject-decision-delay", 0.0, "--speedup", 1000)
    assert r.returncode == 2
    line = r.stderr.strip().splitlines()[-1]
    assert "this machine keeps about" in line and "use --speedup" in line


class StraightOut:
    """A test policy that flies straight east at its full acceleration."""

    message_size, n_max, delta_obs = 0, 8, 3.0
    env_config = {"dt": 0.1, "accel_limit": 0.5, "speed_limit": 2.0, "destination": [0.0, 10.0]}
    guard = None

    def reset(self):
        pass

    def step(self, p, v, nbr_p, nbr_v, msgs, destination, agent_index=None, obstacles=None):
        return np.array([0.5, 0.0]), None


def _fly_runaway(tmp_path, autopilot: str, fence, params: dict | None = None):
    from bridge.fleet import MissionConfig
    from bridge.mission import fly
    from bridge.sim_process import SimProcess

    base, client = free_udp_block(2), free_udp_block(2)
    sim = SimProcess(2, 5.0, autopilot, base, client, homes=[(0.0, 0.0), (0.0, 2.0)],
                     extra=["--lockstep"])
    sim.start()
    try:
        for name, value in (params or {}).items():   # the autopilot's own fence, over MAVLink
            gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{base}", source_system=250)
            for _ in range(3):
                gcs.mav.param_set_send(1, 1, name.encode(), float(value), mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
                time.sleep(0.05)
            gcs.close()
        urls = [f"udpin:0.0.0.0:{e['client_port']}" for e in sim.ready["endpoints"]]
        mission = MissionConfig(drop_every=0, max_time_s=40.0)
        summary, _ = asyncio.run(fly(StraightOut, urls, out=tmp_path / autopilot, speedup=5.0, mission=mission,
                                     lockstep=True, fence=fence))
    finally:
        sim.stop()
    return summary, tmp_path / autopilot


@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_a_runaway_policy_is_stopped_at_the_bridge_fence(tmp_path, autopilot):
    fence = Fence((0.0, 1.0), radius=6.0, ceiling=5.0)
    summary, out = _fly_runaway(tmp_path, autopilot, fence)
    assert [f["reason"] for f in summary["failsafes"]] == ["fence", "fence"]
    assert _outside(out, fence.as_dict()) < 0.0


@pytest.mark.slow
def test_the_simulator_fence_acts_when_the_bridge_fence_is_off(tmp_path):
    summary, out = _fly_runaway(tmp_path, "px4", None, {"GF_MAX_HOR_DIST": 5.0, "GF_ACTION": 2})
    # the autopilot switched to Hold on its own; the controllers saw it and stopped
    assert [f["reason"] for f in summary["failsafes"]] == ["mode", "mode"]
    for i, home in enumerate(((0.0, 0.0), (0.0, 2.0))):
        xy = np.array(list(track(out / f"drone{i}.tlog", GeodeticOrigin(*PX4_DEFAULT_ORIGIN)).values()))[:, :2]
        assert np.hypot(*(xy - home).T).max() < 5.0 + 1.5    # its hold stops it near the fence


@pytest.mark.slow
@pytest.mark.parametrize("setpoint", ["accel", "velocity"])
def test_a_stalled_controller_process_ends_in_hold(tmp_path, setpoint):
    """SIGSTOP the controller process of one of two drones for 3 s, as a stuck companion computer
    (scripts/stall_one_controller.py: one ``consdecaf agent`` process per drone, a real mosquitto
    and ``consdecaf link-relay``). Its vehicle holds after COM_OF_LOSS_T; on SIGCONT the controller
    sees it and stops, and its drone is landed; the other drone flies on."""
    if MOSQUITTO is None:
        pytest.skip("mosquitto is not installed (apt-get install mosquitto; CI installs it)")
    r = subprocess.run([sys.executable, "scripts/stall_one_controller.py", "--drones", "2", "--at", "1", "--stall", "3",
                        "--duration", "8", "--setpoint", setpoint, "--out", str(tmp_path / "stall")],
                       capture_output=True, text=True, cwd=ROOT, timeout=400)
    assert r.returncode == 0, r.stdout + r.stderr
    result = json.loads(r.stdout.strip().splitlines()[-1])
    assert result["exit_codes"] == [0, 0]
    assert result["victim_silent_s"] > 1.0                        # the vehicle went on alone ...
    victim = [f["reason"] for f in result["failsafes"] if f["drone"] == 0]
    assert victim in (["mode"], ["deadline"])                     # ... until its hold
    assert result["beyond_fence_m"] < 0.0                         # the mission area, not a fly-away
    events = [json.loads(line) for line in (tmp_path / "stall" / "agent0" / "drone0.jsonl").read_text().splitlines()]
    assert [e["event"] for e in events if e.get("event") in ("failsafe", "landed")] == ["failsafe", "landed"]
