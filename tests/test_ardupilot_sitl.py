"""``consdecaf fly`` against real ArduCopter SITL (``$ARDUPILOT_SITL``, skipped where absent): five
or six instances with default parameters (ARMING_CHECK 0 aside) over TCP 5760 + 10·I.

ArduCopter streams nothing until asked (the bridge sends SET_MESSAGE_INTERVAL), reports lat/lon 0
before its EKF has a position, and every instance is system id 1 on its own link. The first test
checks the machinery — connect, GUIDED, arm, take off, the policy's setpoints, the fence, land — for
acceleration and velocity setpoints (type_mask 3135 and 3527); the second, the formation: formed,
re-formed after a drop-out, no collision (docs/autopilots.md, docs/results/ardupilot_sitl)."""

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
@pytest.mark.parametrize("policy,instances,drop_s", [("classical", 5, 20), ("bundled", 6, 30)])
def test_arducopter_sitl_swarm_forms_and_reforms_after_a_drop_out(tmp_path, policy, instances, drop_s):
    """Real ArduCopter SITL copters with default parameters (ARMING_CHECK 0 aside) form, lose one
    drone, re-form without it, and no two come closer than ``delta_safe``, on the default
    ``--setpoint auto`` (velocity setpoints with a 0.3 s lead on ArduPilot). Five copters flown by
    the classical controller (map flooding, min-sum matching, PD, the guard; no learning) go down
    to four at 20 s; the bundled student covers 5 to 8 drones, so it flies six down to five (the
    learned network with the relayed rank, and the guard), at 30 s: it took 10-17 s to form. SITL
    runs at half speed (its own ``--speedup 0.5``, the bridge told so): the controllers' deadline
    failsafe holds drones whose telemetry comes whole periods late, which on a loaded 2-core
    machine ended a full-speed flight (docs/results/ardupilot_sitl)."""
    sitl = ArduCopterSitl(tmp_path, instances, speedup=0.5).start()
    out = tmp_path / "run"
    try:
        r = consdecaf("fly", "--connect", ",".join(sitl.urls), "--policy", policy, "--drop-every", 10 * drop_s,
                      "--drop-floor", instances - 1, "--speedup", 0.5, "--connect-timeout", 120, "--out", out,
                      "--quiet", "--no-plot", timeout=900)
    finally:
        sitl.stop()
    assert r.returncode == 0, r.stderr + r.stdout
    summary = json.loads((out / "summary.json").read_text())
    print(json.dumps({k: summary.get(k) for k in ("formed", "time_to_form_s", "final_hd_m", "collisions",
                                                   "min_separation_m", "dropouts", "failsafes", "missed_deadlines")}))
    assert summary["flavour"] == "ardupilot" and summary["setpoint"] == "velocity"
    assert summary["failsafes"] == []
    assert summary["time_to_form_s"] is not None                      # formed before the drop-out
    assert [(d["reason"], d["alive_after"]) for d in summary["dropouts"]] == [("dropped", instances - 1)]
    assert summary["dropouts"][0]["recovery_s"] is not None           # re-formed without it
    assert summary["formed"] and summary["final_hd_m"] < summary["mission"]["formed_tol_m"]
    assert summary["collisions"] == 0
    assert summary["min_separation_m"] >= summary["mission"]["delta_safe_m"]
