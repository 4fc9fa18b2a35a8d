"""``consdecaf fly`` end to end: the real simulator process, real MAVLink, real mosquitto.

Policies here are untrained (tests must not depend on a trained file), so these tests check the
machinery — takeoff, OFFBOARD/GUIDED, streaming, drop-outs, logs, landing — not formation quality.
"""

from __future__ import annotations

import json

import pytest

from bridge.flightlog import read_log

from bridge_helpers import Broker, consdecaf, free_udp_block, tiny_policy


def _fly(tmp_path, *extra, drones=5, timeout=240):
    policy = tiny_policy(tmp_path / "tiny.pt")
    base, client = free_udp_block(drones), free_udp_block(drones)
    out = tmp_path / "run"
    r = consdecaf("fly", "--policy", policy, "--drones", drones, "--speedup", 8, "--out", out,
                  "--base-port", base, "--client-port", client, "--quiet", "--no-plot", *extra, timeout=timeout)
    assert r.returncode == 0, r.stderr + r.stdout
    return json.loads((out / "summary.json").read_text()), out, r


def _events(path):
    return [e["event"] for e in read_log(path) if e["kind"] == "event"]


@pytest.mark.slow
def test_fly_five_drones_px4(tmp_path):
    summary, out, r = _fly(tmp_path, "--drop-every", 30, "--drop-floor", 4, "--max-time", 6)
    for key in ("formed", "time_to_form_s", "final_hd_m", "collisions", "min_separation_m",
                "distance_to_destination_m", "dropouts"):
        assert key in summary
    assert summary["drones_start"] == 5 and summary["drones_end"] == 4
    assert summary["dropouts"][0]["reason"] == "dropped"
    assert summary["collisions"] == 0 and summary["min_separation_m"] > 0.3
    assert summary["decisions"] > 5 * 40
    assert "summary" in r.stdout
    gap = summary["sim2sim"]  # the same policy from the same start in FormationEnv
    assert set(gap) >= {"env_time_to_form_s", "mean_abs_hd_gap_m", "mean_env_hd_m", "mean_flight_hd_m"}
    import numpy as np
    arrays = np.load(out / "trajectory.npz")
    assert arrays["env_hd"].shape == arrays["hd"].shape and np.isfinite(arrays["env_hd"]).all()
    dropped = summary["dropouts"][0]["drone"]
    for i in range(5):
        ev = _events(out / f"drone{i}.jsonl")
        assert ev[:5] == ["connected", "armed", "takeoff", "offboard", "policy"]
        assert "landed" in ev
        assert (out / f"drone{i}.tlog").stat().st_size > 1000
    assert "stopped" in _events(out / f"drone{dropped}.jsonl")
    from pymavlink import mavutil
    tlog = mavutil.mavlink_connection(str(out / "drone0.tlog"))
    kinds = set()
    while (m := tlog.recv_match()) is not None:
        kinds.add(m.get_type())
    assert {"HEARTBEAT", "GLOBAL_POSITION_INT", "SET_POSITION_TARGET_LOCAL_NED"} <= kinds


@pytest.mark.slow
def test_fly_ardupilot_guided(tmp_path):
    summary, out, _ = _fly(tmp_path, "--autopilot", "ardupilot", "--drop-every", 0, "--max-time", 4, drones=3)
    assert summary["flavour"] == "ardupilot"
    log = read_log(out / "drone0.jsonl")
    offboard = [e for e in log if e.get("event") == "offboard"]
    assert offboard and offboard[0]["mode"] == "GUIDED"
    alt = [e["pos"][2] for e in log if e["kind"] == "decision" and e["state"] == "policy"]
    assert min(alt) > 1.5   # held the formation altitude in GUIDED with acceleration setpoints


@pytest.mark.slow
def test_fly_drone_killed_mid_flight(tmp_path):
    # takeoff and OFFBOARD take ~4 s of vehicle time (more when a loaded machine slows the
    # command handshakes, during which vehicle time runs on); kill drone 1 at 10 s and fly long
    # enough after it (16 s from the start of formation flight) for the loss to be noticed.
    summary, out, _ = _fly(tmp_path, "--kill", "1@10", "--drop-every", 0, "--max-time", 16, drones=4)
    assert [(d["drone"], d["reason"]) for d in summary["dropouts"]] == [(1, "lost")]
    assert summary["drones_end"] == 3
    assert "stopped" in _events(out / "drone1.jsonl")
    for i in (0, 2, 3):   # the others kept flying and landed
        assert _events(out / f"drone{i}.jsonl")[-1] == "landed"


@pytest.mark.slow
def test_fly_over_mqtt(tmp_path):
    broker = Broker(tmp_path).start()
    try:
        summary, out, _ = _fly(tmp_path, "--link", broker.url, "--drop-every", 0, "--max-time", 4, drones=3)
    finally:
        broker.stop()
    heard = [e["neighbours"] for e in read_log(out / "drone0.jsonl")
             if e["kind"] == "decision" and e["state"] == "policy"]
    assert max(heard) == 2   # homes are within 3 m: both others were heard through the broker
    # a neighbour's packet is used within a control period or two of the decision that sent it
    # (seconds-old packets once, when the relay took one message per several event-loop passes)
    assert 0.0 <= summary["packet_age_p50_ms"] <= summary["packet_age_p95_ms"] < 1000.0


@pytest.mark.slow
def test_fly_reports_neighbour_packet_age(tmp_path):
    summary, out, r = _fly(tmp_path, "--link-latency", 0.3, "--drop-every", 0, "--max-time", 4, drones=3)
    assert summary["packet_age_p50_ms"] >= 300.0   # the link's 0.3 s shows in every packet used
    ages = [e["age_ms"] for e in read_log(out / "drone1.jsonl")
            if e["kind"] == "decision" and e["state"] == "policy" and e["neighbours"]]
    # the latency is counted on the receiver's vehicle clock, so it holds even when the simulator
    # falls behind --speedup on a loaded machine; that clock is the receiver's last telemetry,
    # up to one 30 Hz GLOBAL_POSITION_INT interval behind the sender's stamp
    assert ages and min(ages) >= 300.0 - 1000.0 / 30 - 1.0 and max(ages) < 500.0
    assert "neighbour packet age" in r.stdout


@pytest.mark.slow
def test_fly_mavsdk_backend(tmp_path):
    summary, out, _ = _fly(tmp_path, "--backend", "mavsdk", "--realtime", "--force", "--drop-every", 0, "--max-time", 3,
                           drones=2)
    ev = read_log(out / "drone0.jsonl")
    assert ev[0]["backend"] == "mavsdk"
    assert summary["decisions"] > 2 * 20
    assert _events(out / "drone1.jsonl")[-1] == "landed"


@pytest.mark.slow
def test_example_fly_formation(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    r = subprocess.run([sys.executable, str(root / "examples" / "fly_formation.py"), "--policy",
                        str(tiny_policy(tmp_path / "p.pt")), "--drones", "2", "--speedup", "8", "--seconds", "2",
                        "--base-port", str(free_udp_block(2)), "--client-port", str(free_udp_block(2)),
                        "--out", str(tmp_path / "ex")], capture_output=True, text=True, timeout=180, cwd=root,
                       env={**__import__("os").environ, "PYTHONPATH": str(root)})
    assert r.returncode == 0, r.stderr
    assert "final_hd_m" in r.stdout


@pytest.mark.slow
def test_fly_with_mavlink2_signing(tmp_path):
    # The simulator rejects unsigned commands, so arming and landing prove the signatures.
    summary, out, _ = _fly(tmp_path, "--signing-key", "ab" * 32, "--drop-every", 0, "--max-time", 2, drones=2)
    assert _events(out / "drone0.jsonl")[-1] == "landed"


@pytest.mark.slow
def test_fly_connect_tcp_ardupilot_sitl_ports(tmp_path):
    """``fly --connect tcp:...`` to the simulator served on TCP 5760 + 10·i like ArduPilot SITL;
    with no --origin the first vehicle's home is the origin of the shared frame."""
    from bridge.frames import GeodeticOrigin
    from bridge.sim_process import SimProcess
    from consdecaf.commands.fly import start_positions

    from bridge_helpers import free_tcp_block

    drones, base = 3, free_tcp_block(3)
    homes = start_positions(drones, 0)
    out = tmp_path / "run"
    with SimProcess(drones, 8, "ardupilot", free_udp_block(drones), free_udp_block(drones), homes=homes,
                    extra=("--tcp", str(base), "--lockstep")) as sim:   # lockstep over TCP too
        urls = [e["connect"] for e in sim.ready["endpoints"]]
        assert urls == [f"tcp:127.0.0.1:{base + 10 * i}" for i in range(drones)]
        r = consdecaf("fly", "--policy", tiny_policy(tmp_path / "tiny.pt"), "--connect", ",".join(urls),
                      "--lockstep", "--speedup", 8, "--drop-every", 0, "--max-time", 4, "--out", out, "--quiet",
                      "--no-plot")
        sim_origin = GeodeticOrigin(*sim.ready["origin"])
    assert r.returncode == 0, r.stderr + r.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["flavour"] == "ardupilot" and summary["drones_end"] == drones
    assert summary["decisions"] > drones * 10   # a vehicle second of decisions each, even on a loaded machine
    origin_enu = sim_origin.to_enu(*summary["origin"])
    assert abs(origin_enu[0] - homes[0][0]) < 0.05 and abs(origin_enu[1] - homes[0][1]) < 0.05
    for i in range(drones):
        ev = _events(out / f"drone{i}.jsonl")
        assert ev[:5] == ["connected", "armed", "takeoff", "offboard", "policy"] and ev[-1] == "landed"
