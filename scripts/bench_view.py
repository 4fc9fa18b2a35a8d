"""Decision latency of ``consdecaf fly`` without the live view, with it and no page, and with a
page connected (a real headless chromium, driven by Playwright).

    python scripts/bench_view.py --drones 8 --speedup 5 --seconds 20 --runs 3

Runs alternate between the three cases (so a machine that gets busier mid-bench spreads over all
of them); each case's number is the median over all its runs' decisions, read from the drone
logs (``latency_ms``: telemetry datagram in → setpoint out, wall time). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from bridge.flightlog import read_log  # noqa: E402
from bridge_helpers import free_port, free_udp_block  # noqa: E402

CASES = ("no view", "view, no page", "view, page connected")


def fly(out: Path, case: str, args, browser) -> dict:
    port = free_port(socket.SOCK_STREAM)
    cmd = [sys.executable, "-c", "import sys; from consdecaf.cli import main; sys.exit(main())", "fly",
           "--drones", str(args.drones), "--speedup", str(args.speedup), "--drop-every", "0",
           "--max-time", str(args.seconds), "--quiet", "--no-plot", "--out", str(out),
           "--base-port", str(free_udp_block(args.drones)), "--client-port", str(free_udp_block(args.drones))]
    if case != "no view":
        cmd += ["--view", "--view-port", str(port)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    page, frames = None, None
    for line in proc.stdout:
        if case == "view, page connected" and "live view at" in line:
            page = browser.new_page()
            page.goto(line.split(" at ")[-1].strip())
            break
    rest = proc.stdout.read()
    if proc.wait() != 0:
        raise SystemExit(f"fly failed:\n{rest}")
    if page is not None:
        frames = page.evaluate("window.viewStats.frames")
        page.close()
    lat = [e["latency_ms"] for i in range(args.drones) for e in read_log(out / f"drone{i}.jsonl")
           if e["kind"] == "decision" and e["state"] == "policy"]
    return {"latencies": lat, "frames": frames}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--drones", type=int, default=8)
    p.add_argument("--speedup", type=float, default=5.0)
    p.add_argument("--seconds", type=float, default=20.0, help="formation flight per run, vehicle s")
    p.add_argument("--runs", type=int, default=3, help="runs per case")
    args = p.parse_args()
    from playwright.sync_api import sync_playwright

    results = {c: {"latencies": [], "frames": [], "run_p50": []} for c in CASES}
    with sync_playwright() as pw, tempfile.TemporaryDirectory() as tmp:
        browser = pw.chromium.launch(executable_path=shutil.which("chromium"), args=["--no-sandbox"])
        for r in range(args.runs):
            for case in CASES:
                got = fly(Path(tmp) / f"{r}-{CASES.index(case)}", case, args, browser)
                results[case]["latencies"] += got["latencies"]
                results[case]["run_p50"].append(round(float(np.median(got["latencies"])), 3))
                if got["frames"] is not None:
                    results[case]["frames"].append(got["frames"])
        browser.close()
    out = {"drones": args.drones, "speedup": args.speedup, "seconds": args.seconds, "runs": args.runs,
           "machine_note": "wall-clock latencies; compare cases of one invocation only", "cases": {}}
    for case, r in results.items():
        lat = np.array(r["latencies"])
        out["cases"][case] = {"decisions": int(lat.size), "p50_ms": round(float(np.median(lat)), 3),
                              "p90_ms": round(float(np.percentile(lat, 90)), 3),
                              "p99_ms": round(float(np.percentile(lat, 99)), 3),
                              "p50_ms_per_run": r["run_p50"],
                              "page_frames_per_run": r["frames"] or None}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
