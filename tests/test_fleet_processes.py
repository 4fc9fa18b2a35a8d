"""A swarm spread over processes (docs/fleet.md), end to end on loopback: one simulator in lockstep,
one mosquitto with the shipped ACL and a password per login, one ``consdecaf link-relay``, 8
``consdecaf agent`` processes on a signed link, and one ``consdecaf observe`` that records the
mission from the simulator's GCS stream and the link without sending anything."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bridge_helpers import Broker, UdpProxy, free_udp_block

ROOT = Path(__file__).resolve().parent.parent
N, DROP, DROP_AT, DURATION, RECORD = 8, 3, 8.0, 17.0, 15.0
SPEEDUP, LOCKSTEP_TIMEOUT = "10", "3"   # lockstep: as fast as this machine keeps; patient under load


def _start(*args, log: Path) -> subprocess.Popen:
    with open(log, "w") as out:   # the child keeps its own copy of the descriptor
        return subprocess.Popen([sys.executable, "-c", "import sys; from consdecaf.cli import main; sys.exit(main())",
                                 *map(str, args)], stdout=out, stderr=subprocess.STDOUT, cwd=ROOT,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True)


def _stop(proc: subprocess.Popen) -> None:
    """SIGINT (Ctrl-C: an agent lands its drone), then SIGKILL if it does not end."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)


def _decisions(path: Path) -> list[dict]:
    return [e for e in map(json.loads, path.read_text().splitlines())
            if e["kind"] == "decision" and e["state"] == "policy"]


@pytest.mark.slow
def test_eight_agent_processes_fly_one_swarm_and_the_observer_records_it(tmp_path):
    acl = ROOT / "examples" / "mosquitto.acl"
    logins = {str(k): f"pw-{k}" for k in range(N)} | {"relay": "pw-relay", "observer": "pw-observer"}
    broker = Broker(tmp_path, users=logins, acl=acl, log=True).start()
    key = tmp_path / "swarm.key"
    key.write_text("ab" * 32)
    link = lambda who: f"mqtt://{who}:{logins[who]}@127.0.0.1:{broker.port}/swarm1"   # noqa: E731
    base, client, gcs, seen = free_udp_block(N), free_udp_block(N), free_udp_block(1), free_udp_block(1)
    # the observer listens behind a proxy that counts every datagram it sends towards the vehicles
    proxy = UdpProxy(gcs, seen)
    sim = subprocess.Popen([sys.executable, "-m", "sitl_sim", "--drones", str(N), "--lockstep", "--lockstep-timeout",
                            LOCKSTEP_TIMEOUT, "--speedup", SPEEDUP, "--base-port", str(base), "--client-port",
                            str(client), "--gcs-port", str(gcs), "--status-period", "0", "--json"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    procs = []
    try:
        ready = json.loads(sim.stdout.readline())["ready"]
        origin = ",".join(f"{v:.7f}" for v in ready["origin"])
        procs.append(_start("link-relay", "--link", link("relay"), "--range", 3, "--speedup", SPEEDUP,
                            "--link-key-file", key, log=tmp_path / "relay.log"))
        observer = _start("observe", "--drones", N, "--mavlink", f"udpin:127.0.0.1:{seen}", "--link", link("observer"),
                          "--link-key-file", key, "--origin", origin, "--max-time", RECORD, "--out", tmp_path / "obs",
                          "--quiet", log=tmp_path / "observe.log")
        procs.append(observer)
        agents = []
        for k in range(N):
            # drones 0-3 listen where the simulator sends (one machine); 4-7 talk to the vehicle's own
            # port first, as an agent on another machine does (the vehicle answers whoever talks to it)
            url = f"udpin:0.0.0.0:{client + k}" if k < N // 2 else f"udpout:127.0.0.1:{base + k}"
            agents.append(_start("agent", "--id", k, "--connect", url, "--link",
                                 link(str(k)), "--link-key-file", key, "--origin", origin, "--swarm", N,
                                 "--lockstep", "--lockstep-timeout", LOCKSTEP_TIMEOUT, "--speedup", SPEEDUP,
                                 "--duration", DURATION, "--out", tmp_path / f"agent{k}",
                                 *(["--drop-at", DROP_AT] if k == DROP else []), log=tmp_path / f"agent{k}.log"))
        procs += agents
        for p in agents + [observer]:
            p.wait(480)
    finally:
        for p in procs:
            _stop(p)
        sim.terminate()
        sim.wait(10)
        proxy.close()
        broker.stop()
    logs = {p.name: p.read_text() for p in tmp_path.glob("*.log") if p.name != "mosquitto.log"}
    assert [p.returncode for p in procs[1:]] == [0] * (N + 1), logs
    for k in range(N):
        assert f"all {N} drones are up: handing over" in logs[f"agent{k}.log"], logs[f"agent{k}.log"]
    s = json.loads((tmp_path / "obs" / "summary.json").read_text())

    # the swarm formed, and the observer saw the hand-over in the roll call and the one drop-out
    assert s["handover"] == "roll call" and s["outcome"] == "completed", s
    assert s["time_to_form_s"] is not None and s["drones_start"] == N and s["drones_end"] == N - 1, s
    (d,) = s["dropouts"]
    assert d["drone"] == DROP and d["reason"] == "dropped" and abs(d["t"] - DROP_AT) <= 0.15, d
    assert s["flight_time_s"] == pytest.approx(RECORD, abs=0.11)
    # a signed link: every packet the observer heard was good, and it heard every decision
    assert not any(s["link_rejected"]["observer"].values()), s["link_rejected"]
    decided = {k: _decisions(tmp_path / f"agent{k}" / f"drone{k}.jsonl") for k in range(N)}
    assert all(s["link_heard"][str(k)] >= len(decided[k]) > 0 for k in range(N)), s["link_heard"]
    # what the observer recorded of each drone is where that drone's own controller logged itself
    traj = np.load(tmp_path / "obs" / "trajectory.npz")
    t, pos = traj["t"], traj["positions"]
    for k in range(N):
        dec = [e for e in decided[k] if t[0] <= e["t"] <= t[-1]]
        assert len(dec) > 20, k
        track = pos[:, k, :2]
        live = ~np.isnan(track[:, 0])
        times = np.array([e["t"] for e in dec])
        inside = (times >= t[live][0]) & (times <= t[live][-1])
        logged = np.array([e["pos"][:2] for e in dec])[inside]
        seen_xy = np.stack([np.interp(times[inside], t[live], track[live, i]) for i in range(2)], axis=1)
        err = np.linalg.norm(seen_xy - logged, axis=1)
        assert np.median(err) < 0.02 and err.max() < 0.1, (k, np.median(err), err.max())
    # the dropped drone is out of the record from its drop-out on, the others to the end
    assert np.isnan(pos[t - t[0] > DROP_AT + 0.15, DROP, 0]).all() and not np.isnan(pos[-1, np.arange(N) != DROP]).any()

    # it sent nothing: not a datagram towards the vehicles, not one MQTT publish (the broker's log)
    assert proxy.returned == 0 and proxy.forwarded > 1000
    broker_log = broker.log.read_text()
    assert re.search(r"Received SUBSCRIBE from consdecaf-observer-", broker_log)
    assert not re.search(r"Received PUBLISH from consdecaf-observer-", broker_log)
    assert re.search(r"Received PUBLISH from consdecaf-rollcall3-", broker_log)   # the log does show publishes
