"""``consdecaf fly`` against real ArduCopter SITL (``$ARDUPILOT_SITL``, skipped where absent): five
instances with default parameters (ARMING_CHECK 0 aside) over TCP 5760 + 10·I, the bundled policy.

ArduCopter streams nothing until asked (the bridge sends SET_MESSAGE_INTERVAL), reports lat/lon 0
before its EKF has a position, and every instance is system id 1 on its own link. This checks the
machinery — connect, GUIDED, arm, take off, the policy's setpoints, the fence, land — for
acceleration and velocity setpoints (type_mask 3135 and 3527), not the formation: ArduCopter shapes
acceleration targets much more slowly than the training model (docs/autopilots.md has what each
formed)."""

from __future__ import annotations

import json

import pytest

from bridge.flightlog import read_log
from bridge_helpers import ARDUPILOT_HOME, ArduCopterSitl, consdecaf


@pytest.mark.slow
@pytest.mark.parametrize("setpoint", ["accel", "velocity"])
def test_fly_real_arducopter_sitl_over_tcp(tmp_path, setpoint):
    sitl = ArduCopterSitl(tmp_path, 5).start()
    out = tmp_path / "run"
    try:   # straight after boot: the bridge waits for a position fix and retries GUIDED/arming
        r = consdecaf("fly", "--connect", ",".join(sitl.urls), "--drop-every", 0, "--max-time", 20,
                      "--connect-timeout", 60, "--out", out, "--quiet", "--no-plot", "--setpoint", setpoint,
                      timeout=400)
    finally:
        sitl.stop()
    assert r.returncode == 0, r.stderr + r.stdout
    summary = json.loads((out / "summary.json").read_text())
    print(json.dumps({k: summary.get(k) for k in ("formed", "final_hd_m", "min_separation_m", "collisions",
                                                   "distance_to_destination_m", "decisions", "latency_p50_ms",
                                                   "missed_deadlines")}))
    assert summary["flavour"] == "ardupilot" and summary["setpoint"] == setpoint
    # ArduCopter follows the policy's accelerations late and overshoots the destination: a drone whose
    # stopping point would leave the mission fence is held there; free-running on a loaded machine,
    # a controller whose decisions keep coming late is held too (docs/safety.md). Nothing else may
    # take a drone out of the swarm, and every hold is on record.
    assert all(d["reason"] in ("failsafe:fence", "failsafe:deadline") for d in summary["dropouts"])
    assert sorted(f["drone"] for f in summary["failsafes"]) == sorted(d["drone"] for d in summary["dropouts"])
    assert summary["drones_end"] + len(summary["dropouts"]) == 5
    # instance 0's home (its altitude as the EKF reports it, within a few centimetres of the site's)
    assert summary["origin"][:2] == pytest.approx(ARDUPILOT_HOME[:2], abs=2e-6)
    assert summary["origin"][2] == pytest.approx(ARDUPILOT_HOME[2], abs=0.5)
    for i in range(5):
        log = read_log(out / f"drone{i}.jsonl")
        events = [e["event"] for e in log if e["kind"] == "event" and e["event"] != "waiting"]
        assert events[:5] == ["connected", "armed", "takeoff", "offboard", "policy"] and events[-1] == "landed"
        alt = [e["pos"][2] for e in log if e["kind"] == "decision" and e["state"] == "policy"]
        assert alt and min(alt) > 1.0   # held near the 2 m formation altitude in GUIDED


@pytest.mark.slow
def test_arducopter_sitl_swarm_forms_and_reforms_after_a_drop_out(tmp_path):
    """Five real ArduCopter SITL copters with default parameters (ARMING_CHECK 0 aside) form, lose
    one drone at 20 s, re-form with four, and no two come closer than ``delta_safe``. What flies
    them is the classical controller (map flooding, min-sum matching, PD, the guard; no learning)
    on velocity setpoints, which ``--setpoint auto`` picks for ArduPilot; the bundled student
    covers 5 to 8 drones, so it could not fly the four left. SITL runs at half speed (its own
    ``--speedup 0.5``, the bridge told so): the controllers' deadline failsafe holds drones whose
    telemetry comes whole periods late, which on a loaded 2-core machine ended a full-speed flight
    (docs/results/ardupilot_sitl)."""
    sitl = ArduCopterSitl(tmp_path, 5, speedup=0.5).start()
    out = tmp_path / "run"
    try:
        r = consdecaf("fly", "--connect", ",".join(sitl.urls), "--policy", "classical", "--drop-every", 200,
                      "--drop-floor", 4, "--speedup", 0.5, "--connect-timeout", 120, "--out", out, "--quiet",
                      "--no-plot", timeout=900)
    finally:
        sitl.stop()
    assert r.returncode == 0, r.stderr + r.stdout
    summary = json.loads((out / "summary.json").read_text())
    print(json.dumps({k: summary.get(k) for k in ("formed", "time_to_form_s", "final_hd_m", "collisions",
                                                   "min_separation_m", "dropouts", "failsafes", "missed_deadlines")}))
    assert summary["flavour"] == "ardupilot" and summary["setpoint"] == "velocity"
    assert summary["failsafes"] == []
    assert summary["time_to_form_s"] is not None                      # formed before the drop-out
    assert [(d["reason"], d["alive_after"]) for d in summary["dropouts"]] == [("dropped", 4)]
    assert summary["dropouts"][0]["recovery_s"] is not None           # re-formed with the four left
    assert summary["formed"] and summary["final_hd_m"] < summary["mission"]["formed_tol_m"]
    assert summary["collisions"] == 0
    assert summary["min_separation_m"] >= summary["mission"]["delta_safe_m"]
