"""Robustness of the bridge in flight (issue 6): a broker restart, a drone that answers garbage or
falls silent and comes back, Ctrl-C while the drones are in the air.

Everything is real: the simulator process, MAVLink over UDP, mosquitto, ``consdecaf fly`` as a
child process. The policy is untrained (``tiny_policy``): these tests check that the vehicles stay
safe and land, not the formation. 3 drones at speedup 8; faults are cued on ``fly``'s progress
line (one per vehicle second since the policy took over).
"""

from __future__ import annotations

import contextlib

import json
import signal
import time

import numpy as np
import pytest

from bridge.flightlog import read_log

from bridge_helpers import Broker, FlyRun, UdpProxy, tiny_policy

SPEEDUP = 5
DRONES = 3


def _ports():
    """(vehicle base, client base): two checked-free ranges of DRONES UDP ports that do not overlap."""
    from sitl_sim.testing import free_port_bases

    return free_port_bases(DRONES)


def _fly_args(tmp_path, out, *extra):
    base, client = _ports()
    return ("fly", "--policy", tiny_policy(tmp_path / "tiny.pt"), "--drones", DRONES, "--speedup", SPEEDUP,
            "--out", out, "--base-port", base, "--client-port", client, "--no-plot", "--drop-every", 0, *extra)


def _events(log):
    return [e for e in log if e["kind"] == "event"]


def _names(log):
    return [e["event"] for e in _events(log)]


def _event_t(log, name):
    return next(e["t"] for e in _events(log) if e["event"] == name)


def _policy_decisions(log, after=-np.inf):
    return [e for e in log if e["kind"] == "decision" and e["state"] == "policy" and e["t"] > after]


@pytest.mark.slow
def test_broker_restart_mid_flight_holds_then_reconnects(tmp_path):
    broker = Broker(tmp_path).start()
    out = tmp_path / "run"
    run = FlyRun(*_fly_args(tmp_path, out, "--link", broker.url, "--max-time", 24))
    try:
        run.wait_t(4)                     # formation flight under way, through the broker
        broker.stop()
        time.sleep(1.0)                   # 5 vehicle seconds without a broker
        broker.start()                    # same port, same config
        rc, stdout, stderr = run.finish(120)
    finally:
        run.kill()
        broker.stop()
    assert rc == 0, stderr + stdout
    assert stderr.strip() == "", stderr   # no tracebacks, no "Task exception was never retrieved"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["drones_end"] == DRONES and summary["dropouts"] == []
    assert summary["collisions"] == 0
    for i in range(DRONES):
        log = read_log(out / f"drone{i}.jsonl")
        names = _names(log)
        assert "link_down" in names and "link_up" in names, names
        down, up = _event_t(log, "link_down"), _event_t(log, "link_up")
        assert down < up
        assert names[-2:] == ["land", "landed"]
        # While the broker was away: position-hold setpoints, the vehicle stayed put.
        held = [e for e in log if e["kind"] == "decision" and down <= e["t"] < up]
        assert len(held) > 20 and {e["state"] for e in held} == {"hold"}
        xy = np.array([e["pos"][:2] for e in held])
        assert np.ptp(xy, axis=0).max() < 1.0
        assert min(e["pos"][2] for e in held) > 1.5
        # After the reconnect the policy flies again and the drones hear each other again.
        after = _policy_decisions(log, up)
        assert len(after) > 20
        assert max(e["neighbours"] for e in after) >= 1


@contextlib.contextmanager
def _proxied_fly(tmp_path, out, proxied: int, extra=()):
    """The simulator started here; drone ``proxied`` talks to the bridge through a :class:`UdpProxy`.
    Yields ``(sim, proxy, run)`` and stops all three on the way out."""
    from bridge.sim_process import SimProcess
    from consdecaf.commands.fly import start_positions

    base, client = _ports()
    bridge_port = client + DRONES + 10   # between the two ranges (100 apart)
    sim = SimProcess(DRONES, SPEEDUP, base_port=base, client_port=client, homes=start_positions(DRONES, 0))
    sim.start()
    proxy = UdpProxy(client + proxied, bridge_port)
    urls = [f"udpin:0.0.0.0:{bridge_port if i == proxied else client + i}" for i in range(DRONES)]
    run = FlyRun("fly", "--policy", tiny_policy(tmp_path / "tiny.pt"), "--connect", ",".join(urls),
                 "--speedup", SPEEDUP, "--force", "--out", out, "--no-plot", "--drop-every", 0, *extra)
    try:
        yield sim, proxy, run
    finally:
        run.kill()
        proxy.close()
        sim.stop()


@pytest.mark.slow
def test_drone_answering_garbage_keeps_flying_and_so_do_the_others(tmp_path):
    out = tmp_path / "run"
    with _proxied_fly(tmp_path, out, 1, ("--max-time", 12)) as (sim, proxy, run):
        run.wait_t(2)
        proxy.mode = "mixed"              # real frames with random bytes, truncated and corrupt frames
        rc, stdout, stderr = run.finish(120)
    assert rc == 0, stderr + stdout
    assert proxy.injected > 500
    summary = json.loads((out / "summary.json").read_text())
    assert summary["dropouts"] == [] and summary["drones_end"] == DRONES
    t_garbage = None
    for i in range(DRONES):
        log = read_log(out / f"drone{i}.jsonl")
        assert _names(log)[-2:] == ["land", "landed"]
        if i == 1:
            t_garbage = _event_t(log, "policy") + 2
    for i in range(DRONES):   # every drone, the noisy one too, flew the policy to the end
        log = read_log(out / f"drone{i}.jsonl")
        after = _policy_decisions(log, t_garbage + 1)
        assert len(after) > 50
        assert max(e["t"] for e in after) > t_garbage + 6


@pytest.mark.slow
def test_drone_garbage_then_silent_then_back_is_landed_others_fly_on(tmp_path):
    out = tmp_path / "run"
    with _proxied_fly(tmp_path, out, 1, ("--max-time", 20)) as (sim, proxy, run):
        run.wait_t(2)
        proxy.mode = "garbage"            # nothing but garbage: no valid telemetry from drone 1
        time.sleep(0.4)
        proxy.mode = "silent"             # then nothing at all, as while it reboots
        time.sleep(0.8)
        proxy.mode = "forward"            # and it answers again
        rc, stdout, stderr = run.finish(120)
    assert rc == 0, stderr + stdout
    summary = json.loads((out / "summary.json").read_text())
    assert [(d["drone"], d["reason"]) for d in summary["dropouts"]] == [(1, "lost")]
    assert summary["drones_end"] == DRONES - 1
    log1 = read_log(out / "drone1.jsonl")
    names = _names(log1)
    stopped = next(e for e in _events(log1) if e["event"] == "stopped")
    assert stopped["reason"] == "lost"
    # Its telemetry came back: out of the swarm, so it is landed rather than left hovering.
    assert names[-2:] == ["land", "landed"]
    for i in (0, 2):
        log = read_log(out / f"drone{i}.jsonl")
        assert _names(log)[-2:] == ["land", "landed"]
        after = _policy_decisions(log, stopped["t"])
        assert len(after) > 100                      # kept flying the formation for > 10 vehicle s


@pytest.mark.slow
def test_ctrl_c_in_formation_flight_lands_every_drone(tmp_path):
    out = tmp_path / "run"
    run = FlyRun(*_fly_args(tmp_path, out, "--max-time", 120))
    try:
        run.wait_t(3)
        run.signal(signal.SIGINT)         # to the whole process group, as a terminal's Ctrl-C
        rc, stdout, stderr = run.finish(120)
    finally:
        run.kill()
    assert rc == 130, stderr + stdout
    lines = [ln for ln in stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "interrupted" in lines[0] and "Traceback" not in stderr, stderr
    for i in range(DRONES):
        log = read_log(out / f"drone{i}.jsonl")
        assert _names(log)[-2:] == ["land", "landed"], _names(log)
        assert _event_t(log, "land") < 3 + _event_t(log, "policy") + 5   # landed at once, not at max-time
