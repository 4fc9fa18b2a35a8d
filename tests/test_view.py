"""The live view (docs/view.md): snapshots, the page server, replay, and the page in a real
headless chromium driven by Playwright during a real ``consdecaf fly --view``."""

from __future__ import annotations

import asyncio
import json
import math
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from bridge.flightlog import FlightLog

from bridge_helpers import FlyRun, consdecaf, free_port, free_udp_block

SNAPSHOT_KEYS = {"t", "drones", "links", "targets", "centroid", "destination", "hd", "distance", "alive",
                 "drops", "status", "since_drop_s"}
DRONE_KEYS = {"id", "p", "v", "alive", "state", "mode", "latency_ms", "neighbours"}


def write_flight(folder: Path, n: int = 4, samples: int = 30, drop_at: int = 15, dropped: int = 2) -> Path:
    """A flight log folder as ``consdecaf fly`` writes one: n drones flying north, one dropped."""
    folder.mkdir(parents=True, exist_ok=True)
    t = 100.0 + 0.1 * np.arange(samples)
    pos = np.zeros((samples, n, 3))
    pos[:, :, 0] = np.arange(n) * 1.0
    pos[:, :, 1] = 0.5 * (t - t[0])[:, None]
    pos[:, :, 2] = 2.0
    pos[drop_at:, dropped] = np.nan
    alive = np.where(np.arange(samples) < drop_at, n, n - 1)
    np.savez(folder / "trajectory.npz", t=t, positions=pos, hd=np.linspace(1, 0.1, samples),
             distance=np.linspace(10, 8, samples), alive=alive)
    summary = {"dropouts": [{"t": round(0.1 * drop_at, 2), "drone": dropped, "reason": "dropped",
                             "alive_after": n - 1, "recovery_s": None}],
               "mission": {"destination": [0.0, 10.0], "spacing_m": 1.0, "formed_tol_m": 0.15, "link_range_m": 1.5},
               "formed": False, "drones_start": n, "drones_end": n - 1}
    (folder / "summary.json").write_text(json.dumps(summary))
    for i in range(n):
        log = FlightLog(folder / f"drone{i}.jsonl")
        log.event(t[0] - 1, "offboard", mode="OFFBOARD")
        for k in range(samples if i != dropped else drop_at):
            log.decision(t[k], "policy", pos[k, i], [0.0, 0.5, 0.0], [0.0, 0.1], 0.0, n - 1, 0.002, 0.1)
        if i == dropped:
            log.event(t[drop_at], "stopped", reason="dropped")
            log.event(t[drop_at] + 0.1, "land")
        log.close()
    return folder


# -- fast ---------------------------------------------------------------------------------------------
def test_replay_snapshots_of_a_recorded_flight(tmp_path):
    from bridge.view.replay import load_flight

    flight = load_flight(write_flight(tmp_path / "run"))
    frames = flight["frames"]
    assert flight["meta"]["source"] == "replay" and flight["meta"]["n"] == 4 and len(frames) == 30
    json.dumps(flight)   # JSON as it is (no NaN: json.dumps would write it, browsers reject it)
    assert "NaN" not in json.dumps(flight)
    for f in frames:
        assert set(f) == SNAPSHOT_KEYS
        assert len(f["drones"]) == 4 and all(set(d) == DRONE_KEYS for d in f["drones"])
        assert len(f["targets"]) == f["alive"]   # formation(alive) at the centroid
        np.testing.assert_allclose(np.mean(f["targets"], axis=0), f["centroid"], atol=1e-3)
    before, after = frames[14], frames[15]
    assert before["alive"] == 4 and not before["drops"] and before["status"] == "forming"
    assert after["alive"] == 3 and after["drops"][0]["drone"] == 2 and after["status"] == "re-forming"
    out = after["drones"][2]
    assert not out["alive"] and out["state"] == "stopped" and out["mode"] == "OFFBOARD"
    assert frames[16]["drones"][2]["mode"] == "LAND"   # its land event, 0.1 s after the drop-out
    assert out["p"] == before["drones"][2]["p"]   # greyed out where it was last seen
    # links: 1 m apart, range 1.5 m → neighbours in the row only, never the dropped drone
    assert before["links"] == [[0, 1], [1, 2], [2, 3]] and after["links"] == [[0, 1]]
    assert after["drones"][0]["latency_ms"] == 2.0 and after["drones"][0]["mode"] == "OFFBOARD"


def _fake_fleet(n=3):
    from bridge.record import FlightRecord

    rec = FlightRecord(n, (0.0, 10.0), 0.15, 0.5, 0.3)
    pos = np.array([[i * 1.0, 0.0, 2.0] for i in range(n)])
    in_swarm = np.ones(n, bool)
    status = rec.sample(10.0, pos, in_swarm)
    in_swarm[n - 1] = False
    rec.drop(10.05, n - 1, "dropped")
    status = rec.sample(10.1, pos, in_swarm)
    status["t_rel"] = 0.1
    flavour = SimpleNamespace(mode_name=lambda mode: "OFFBOARD")
    agents = []
    for i in range(n):
        others = [SimpleNamespace(sender=j) for j in range(n) if j != i]
        agents.append(SimpleNamespace(
            id=i, state="policy", latencies=[0.001 * (i + 1)], config=SimpleNamespace(neighbour_timeout_s=0.5),
            link=SimpleNamespace(neighbours=lambda age, o=others: [(pk, 0.0) for pk in o]),
            vehicle=SimpleNamespace(flavour=flavour, telemetry=SimpleNamespace(
                position=pos[i], velocity=np.array([0.0, 1.0, 0.0]), custom_mode=0))))
    return SimpleNamespace(record=rec, t0=10.0, agents=agents, in_swarm=in_swarm), status


def test_live_snapshot_from_the_fleet_state():
    from bridge.view.snapshot import live_snapshot, record_history

    fleet, status = _fake_fleet()
    snap = live_snapshot(fleet, status)
    assert set(snap) == SNAPSHOT_KEYS and snap["alive"] == 2 and len(snap["targets"]) == 2
    assert snap["links"] == [[0, 1]]   # what the endpoints heard, among drones still in the swarm
    assert [d["latency_ms"] for d in snap["drones"]] == [1.0, 2.0, None]
    assert snap["drops"] == [{"t": 0.05, "drone": 2, "reason": "dropped"}] and snap["since_drop_s"] == 0.05
    history = list(record_history(fleet))
    assert [f["alive"] for f in history] == [3, 2] and all(set(f) == SNAPSHOT_KEYS for f in history)


def test_a_slow_page_loses_frames_and_never_blocks():
    from bridge.view.server import _Page

    class Stuck:   # a page that never reads: every send waits forever
        async def send_str(self, text):
            await asyncio.Event().wait()

    async def main():
        page = _Page(Stuck(), queue_size=3)
        for k in range(10):
            page.offer(str(k))   # synchronous: the fleet's callback never awaits a page
        await asyncio.sleep(0)
        page.task.cancel()
        return page

    page = asyncio.run(main())
    assert page.queue.qsize() <= 3 and page.dropped >= 6


def test_live_server_builds_nothing_without_a_page_and_streams_to_one():
    import aiohttp

    from bridge.view.server import ViewServer

    fleet, status = _fake_fleet()

    async def main():
        server = ViewServer("127.0.0.1", free_port(), max_hz=1e6)
        await server.start()
        try:
            server.observe(fleet, status)   # no page: nothing built
            await asyncio.sleep(0.01)
            assert server.frames_sent == 0
            async with aiohttp.ClientSession() as s, s.ws_connect(server.url + "ws") as ws:
                meta = json.loads((await ws.receive()).data)
                history = json.loads((await ws.receive()).data)
                while not server.pages:   # registered after the history
                    await asyncio.sleep(0.01)
                server.observe(fleet, status)
                frame = json.loads((await ws.receive(timeout=10)).data)
                await server.stop({"formed": False})
                end = json.loads((await ws.receive(timeout=10)).data)
        finally:
            await server.stop()
        return meta, history, frame, end, server

    meta, history, frame, end, server = asyncio.run(main())
    assert meta["type"] == "meta" and meta["meta"]["source"] == "live" and meta["meta"]["formed_tol_m"] == 0.15
    assert history["type"] == "history" and [f["alive"] for f in history["frames"]] == [3, 2]
    assert frame["type"] == "frame" and set(frame["frame"]) == SNAPSHOT_KEYS and server.frames_sent == 1
    assert end == {"type": "end", "summary": {"formed": False}}


def test_replay_server_serves_the_page_and_the_flight(tmp_path):
    import aiohttp

    from bridge.view.replay import load_flight
    from bridge.view.server import ViewServer

    async def main():
        server = ViewServer("127.0.0.1", free_port(), replay=load_flight(write_flight(tmp_path / "run")))
        await server.start()
        try:
            async with aiohttp.ClientSession() as s:
                async with s.get(server.url) as r:
                    page = await r.text()
                    assert r.status == 200 and r.content_type == "text/html"
                async with s.get(server.url + "meta.json") as r:
                    meta = await r.json()
                async with s.get(server.url + "frames.json") as r:
                    data = await r.json()
        finally:
            await server.stop()
        return page, meta, data

    page, meta, data = asyncio.run(main())
    assert "<canvas" in page and "http" not in page.split("<script>")[1]   # inline, nothing fetched elsewhere
    assert meta["source"] == "replay" and len(data["frames"]) == 30 and set(data["frames"][0]) == SNAPSHOT_KEYS


def _error_line(r):
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    return lines[0]


def test_view_of_a_folder_that_is_not_a_flight_log(tmp_path):
    (tmp_path / "empty").mkdir()
    line = _error_line(consdecaf("view", tmp_path / "empty", timeout=60))
    assert "is not a flight log" in line and "trajectory.npz" in line
    assert "is not a folder" in _error_line(consdecaf("view", tmp_path / "missing", timeout=60))


def test_port_in_use_is_one_line(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        line = _error_line(consdecaf("view", write_flight(tmp_path / "run"), "--port", port, timeout=60))
        assert f"port {port}" in line and "in use" in line
        line = _error_line(consdecaf("fly", "--view", "--view-port", port, "--drones", 2,
                                     "--base-port", free_udp_block(2), "--client-port", free_udp_block(2),
                                     timeout=120))
        assert line.startswith("consdecaf fly: error: --view-port:") and "in use" in line


# -- slow: the page in a real headless chromium ----------------------------------------------------------
CHROMIUM = shutil.which("chromium")


def _browser(p):
    return p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])   # root in CI containers


def _url(lines, prefix, proc, timeout=120.0):
    """The URL a command prints on a line with ``prefix``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for line in list(lines):
            if prefix in line:
                return line.split(" at ")[-1].split()[0]
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    raise AssertionError(f"no '{prefix}' line: " + "".join(lines))


@pytest.fixture(scope="module")
def playwright():
    if CHROMIUM is None:
        pytest.skip("chromium is not installed (apt-get install chromium; .ci/run installs it)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install -e '.[test]')")
    with sync_api.sync_playwright() as p:
        yield p


@pytest.fixture(scope="module")
def live_flight(playwright, tmp_path_factory):
    """A 5-drone ``fly --view`` watched by a page from take-off: the page's observations, a
    screenshot, and the flight's folder."""
    tmp = tmp_path_factory.mktemp("live")
    out, port = tmp / "run", free_port()
    browser = _browser(playwright)   # started first: the page must be there before the drop-out
    page = browser.new_page(viewport={"width": 1400, "height": 800})
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    fly = FlyRun("fly", "--view", "--view-port", port, "--speedup", 5, "--drones", 5, "--drop-every", 40,
                 "--drop-floor", 4, "--max-time", 10, "--quiet", "--no-plot", "--out", out,
                 "--base-port", free_udp_block(5), "--client-port", free_udp_block(5))
    try:
        url = _url(fly.lines, "live view at", fly.proc)
        page.goto(url)
        page.wait_for_function("window.viewStats.maxAlive >= 5", timeout=120_000)
        before = page.evaluate("window.viewStats.last.drones.map(d => d.p)")
        second = browser.new_page()                       # a second tab, opened and closed mid-flight
        second.goto(url)
        second.wait_for_function("window.viewStats.frames > 3", timeout=60_000)
        second.close()
        page.wait_for_function("Number(document.body.dataset.alive) === 4 && Number(document.body.dataset.greyed) >= 1",
                               timeout=120_000)
        after = page.evaluate("window.viewStats.last.drones.map(d => d.p)")
        observed = {"swarm_size": page.inner_text("#swarm-size"), "status": page.inner_text("#status"),
                    "stats": page.evaluate("({frames: viewStats.frames, maxAlive: viewStats.maxAlive})"),
                    "moved": max(math.dist(a[:2], b[:2]) for a, b in zip(before, after))}
        shot = tmp / "live.png"
        page.screenshot(path=str(shot))
        rc, stdout, stderr = fly.finish(180)
    finally:
        fly.kill()
        browser.close()
    assert rc == 0, stdout + stderr
    return {"out": out, "shot": shot, "observed": observed, "errors": errors, "stdout": stdout}


@pytest.mark.slow
def test_live_page_shows_the_swarm_and_a_drop_out(live_flight):
    obs = live_flight["observed"]
    assert obs["swarm_size"] == "4" and obs["stats"]["maxAlive"] == 5 and obs["stats"]["frames"] > 5
    assert obs["moved"] > 0.1                              # the drones move between two snapshots
    summary = json.loads((live_flight["out"] / "summary.json").read_text())
    assert summary["missed_deadlines"] == 0                # two tabs, one closed: the flight went on
    assert obs["status"] in ("re-forming", "formed", "flight over")
    assert live_flight["shot"].stat().st_size > 10_000
    assert not live_flight["errors"]
    assert "fly: live view at http://127.0.0.1:" in live_flight["stdout"]


@pytest.mark.slow
def test_replay_of_the_flight_scrubs(live_flight, playwright, tmp_path):
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-c", "import sys; from consdecaf.cli import main; sys.exit(main())",
                             "view", str(live_flight["out"]), "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=Path(__file__).resolve().parent.parent)
    lines = []
    import threading

    threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True).start()
    browser = _browser(playwright)
    try:
        url = _url(lines, "view: replay of", proc, timeout=60)
        page = browser.new_page(viewport={"width": 1400, "height": 800})
        page.goto(url)
        page.wait_for_function("Number(document.body.dataset.frames) > 0", timeout=30_000)
        frames = int(page.evaluate("document.body.dataset.frames"))
        assert page.evaluate("document.body.dataset.alive") == "5"   # the first sample: all five
        page.fill("#scrub", str(frames - 1))
        page.dispatch_event("#scrub", "input")
        assert page.evaluate("document.body.dataset.frame") == str(frames - 1)
        assert page.inner_text("#swarm-size") == "4" and page.evaluate("document.body.dataset.greyed") == "1"
        page.click("#play")   # from the end, play starts over
        page.wait_for_function(f"Number(document.body.dataset.frame) > 0 && Number(document.body.dataset.frame) < {frames - 1}",
                               timeout=30_000)
        page.click("#play")   # pause
        last = page.evaluate("fetch('frames.json').then(r => r.json()).then(d => d.frames[d.frames.length - 1])")
        recorded = np.load(live_flight["out"] / "trajectory.npz")["positions"][-1]
        for d in last["drones"]:                           # the replay ends where the flight ended
            if d["alive"]:
                assert math.dist(d["p"][:2], recorded[d["id"]][:2]) < 0.01
        shot = tmp_path / "replay.png"
        page.screenshot(path=str(shot))
        assert shot.stat().st_size > 10_000
    finally:
        browser.close()
        proc.terminate()
        proc.wait(10)


def test_a_view_beyond_this_machine_is_warned_about():
    from bridge.view.server import exposed_warning

    assert exposed_warning("127.0.0.1", 8765) is None and exposed_warning("localhost", 8765) is None
    line = exposed_warning("0.0.0.0", 8765)
    assert "0.0.0.0:8765" in line and "without authentication" in line
