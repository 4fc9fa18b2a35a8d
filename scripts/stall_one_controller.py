"""One drone's controller process stalls mid-flight: SIGSTOP for ``--stall`` seconds, then SIGCONT.

    python scripts/stall_one_controller.py --out runs/stall --setpoint velocity --autopilot px4
    python scripts/stall_one_controller.py --out runs/stall --setpoint accel --drones 5 --at 3 --stall 2

The swarm flies as on separate companion computers: ``python -m sitl_sim`` with ``--drones``
vehicles, a mosquitto broker on a free port, a ``consdecaf link-relay`` (the radio range) and one
``consdecaf agent`` process per drone, each in its own folder under ``--out``. When the stalled
drone's log says its policy has flown ``--at`` vehicle seconds, its process is stopped; the others
fly on and, after 0.5 s of silence, no longer see it. Its vehicle meanwhile holds the last
setpoint until the autopilot's offboard-loss failsafe (PX4 ``COM_OF_LOSS_T`` 1 s, ArduCopter
``GUID_TIMEOUT`` 3 s). At the end the script prints one JSON line: the closest two drones over
every position the vehicles reported (``bridge.tracks``), the farthest beyond the fences, and
each agent's failsafes. Needs ``mosquitto`` on the PATH (or in /usr/sbin).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bridge.frames import PX4_DEFAULT_ORIGIN, GeodeticOrigin  # noqa: E402
from bridge.tracks import beyond_fence, closest_pair, closest_to, longest_silence, tracks  # noqa: E402
from consdecaf.commands.fly import start_positions  # noqa: E402

CLI = [sys.executable, "-c", "import sys; from consdecaf.cli import main; sys.exit(main())"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _policy_time(log: Path) -> float | None:
    """Vehicle seconds the policy has flown, from an agent's JSONL log (None before it took over)."""
    if not log.exists():
        return None
    start = last = None
    for line in log.read_text().splitlines():
        try:
            entry = json.loads(line)
        except ValueError:   # a line still being written
            continue
        if entry.get("event") == "policy":
            start = entry["t"]
        if "t" in entry:
            last = entry["t"]
    return None if start is None or last is None else last - start


def speeds(track: dict, t0: float, t1: float, over: int = 6) -> tuple[float, float]:
    """Horizontal speed (m/s) of a track at ``t0`` and its largest from ``t0`` to ``t1``, each over
    ``over`` samples (positions come in whole 1e-7 degrees, about 1 cm)."""
    ts = [t for t in sorted(track) if t0 <= t * 1e-3 <= t1]
    if len(ts) <= over:
        return float("nan"), float("nan")
    v = [float(np.hypot(*(track[b][:2] - track[a][:2]))) / ((b - a) * 1e-3) for a, b in zip(ts, ts[over:])]
    return v[0], max(v)


def fly(out: Path, drones: int, setpoint: str, autopilot: str, victim: int, at: float, stall: float,
        duration: float, seed: int, neighbour_timeout: float = 0.5, obstacle_memory: float = 10.0) -> dict:
    mosquitto = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
    if not os.access(mosquitto, os.X_OK):
        raise SystemExit("stall_one_controller: mosquitto is not installed (apt-get install mosquitto)")
    out.mkdir(parents=True, exist_ok=True)
    procs: list[subprocess.Popen] = []
    conf = Path(tempfile.mkdtemp()) / "mosquitto.conf"
    port = _free_port()
    conf.write_text(f"listener {port} 127.0.0.1\npersistence false\nlog_dest none\nallow_anonymous true\n"
                    + ("user root\n" if os.geteuid() == 0 else ""))
    link = f"mqtt://127.0.0.1:{port}/stall"
    base, client = _free_port(), None
    try:
        procs.append(subprocess.Popen([mosquitto, "-c", str(conf)], stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL))
        homes = ";".join(f"{x:.3f},{y:.3f}" for x, y in start_positions(drones, seed))
        for _ in range(50):   # a block of free UDP ports for the vehicles and their clients
            base, client = _free_port(), _free_port()
            if abs(base - client) > drones and max(base, client) + drones < 65000:
                break
        sim = subprocess.Popen([sys.executable, "-m", "sitl_sim", "--drones", str(drones), "--autopilot", autopilot,
                                "--base-port", str(base), "--client-port", str(client), "--homes", homes,
                                "--status-period", "0", "--json", "--gcs-port", "off"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        procs.append(sim)
        if "ready" not in sim.stdout.readline():
            raise SystemExit(f"stall_one_controller: the simulator did not start: {sim.stderr.read()}")
        time.sleep(0.5)   # the broker is up by now
        procs.append(subprocess.Popen([*CLI, "link-relay", "--link", link, "--range", "3"], cwd=ROOT,
                                      stdout=(out / "relay.log").open("w"), stderr=subprocess.STDOUT))
        origin = ",".join(str(v) for v in PX4_DEFAULT_ORIGIN)
        agents = []
        for i in range(drones):
            folder = out / f"agent{i}"
            agents.append(subprocess.Popen(
                [*CLI, "agent", "--id", str(i), "--connect", f"udpin:0.0.0.0:{client + i}", "--link", link,
                 f"--origin={origin}", "--duration", str(duration), "--out", str(folder), "--setpoint", setpoint,
                 "--seed", str(seed), "--neighbour-timeout", str(neighbour_timeout),
                 "--obstacle-memory", str(obstacle_memory)],
                cwd=ROOT, stdout=(out / f"agent{i}.txt").open("w"), stderr=subprocess.STDOUT,
                env=dict(os.environ, PYTHONUNBUFFERED="1")))
        procs.extend(agents)
        log = out / f"agent{victim}" / f"drone{victim}.jsonl"
        deadline = time.monotonic() + 180
        while (_policy_time(log) or -1.0) < at:
            if time.monotonic() > deadline or agents[victim].poll() is not None:
                raise SystemExit(f"stall_one_controller: drone {victim}'s policy did not fly {at:g} s")
            time.sleep(0.05)
        agents[victim].send_signal(signal.SIGSTOP)
        time.sleep(stall)
        agents[victim].send_signal(signal.SIGCONT)
        codes = [a.wait(duration + 120) for a in agents]
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    summaries = [json.loads((out / f"agent{i}" / "summary.json").read_text()) for i in range(drones)]
    all_tracks = [t for i in range(drones) for t in tracks(out / f"agent{i}", GeodeticOrigin(*PX4_DEFAULT_ORIGIN))]
    d, t, pair = closest_pair(all_tracks)
    air = closest_pair(all_tracks, above=0.5)   # both in the air: not one landing beside a landed one
    start, silent = longest_silence(out / f"agent{victim}" / f"drone{victim}.tlog")
    return {"setpoint": setpoint, "autopilot": autopilot, "victim": victim, "at_s": at, "stall_s": stall,
            "neighbour_timeout_s": neighbour_timeout, "obstacle_memory_s": obstacle_memory,
            "victim_silent_from_s": round(start, 3), "victim_silent_s": round(silent, 3),
            "victim_speed_m_s": [round(x, 2) for x in speeds(all_tracks[victim], start, start + silent + 1.0)],
            "closest_to_victim_m": round(closest_to(all_tracks, victim, start, above=0.5), 3),
            "closest_pair_m": round(d, 3), "closest_pair_t_s": t, "closest_pair": pair,
            "closest_airborne_m": round(air[0], 3), "closest_airborne_t_s": air[1], "closest_airborne": air[2],
            "beyond_fence_m": round(max(beyond_fence(all_tracks, s["fence"]) for s in summaries), 2),
            "failsafes": [{"drone": f["drone"], "reason": f["reason"], "t": f["t"]}
                          for s in summaries for f in s["failsafes"]],
            "collisions": [s["collisions"] for s in summaries], "exit_codes": codes}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--drones", type=int, default=5)
    p.add_argument("--setpoint", choices=["auto", "accel", "velocity"], default="auto")
    p.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4")
    p.add_argument("--victim", type=int, default=0, help="the drone whose controller stalls (default 0)")
    p.add_argument("--at", type=float, default=3.0, help="vehicle s of policy flight before the stall (default 3)")
    p.add_argument("--stall", type=float, default=2.0, help="wall s the process stays stopped (default 2)")
    p.add_argument("--duration", type=float, default=20.0, help="each agent's formation flight, vehicle s")
    p.add_argument("--seed", type=int, default=0, help="start positions (as consdecaf fly --seed)")
    p.add_argument("--neighbour-timeout", type=float, default=0.5, help="the agents' --neighbour-timeout (default 0.5)")
    p.add_argument("--obstacle-memory", type=float, default=10.0, help="the agents' --obstacle-memory (default 10)")
    a = p.parse_args()
    result = fly(a.out, a.drones, a.setpoint, a.autopilot, a.victim, a.at, a.stall, a.duration, a.seed,
                 a.neighbour_timeout, a.obstacle_memory)
    (a.out / "result.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
