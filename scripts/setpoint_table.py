"""The tables of docs/results/safety/setpoint_type/README.md from the flights its run.sh made.

    python scripts/setpoint_table.py runs/setpoint_type docs/results/safety/setpoint_type

Reads every ``lockstep_*``, ``overload_*`` (``summary.json`` and the drones' ``.tlog``) and
``stall_*`` (``result.json`` of scripts/stall_one_controller.py) folder under RUNS, writes the
per-run numbers to OUT/results.json and prints the three tables (markdown), with the median and
the worst case over repetitions of the free-running cases.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bridge.frames import GeodeticOrigin  # noqa: E402
from bridge.tracks import beyond_fence, closest_pair, longest_silence, tracks  # noqa: E402

AIRBORNE = 0.5   #: m (ENU z): both drones above it, so a drone landing beside a landed one is left out
NAME = re.compile(r"(lockstep|overload|stall)_(px4|ardupilot)_(accel|velocity)_(s\d+|r\d+|at[\d.]+)(?:_nt([\d.]+))?$")


def flight(folder: Path) -> dict:
    """The numbers of one ``consdecaf fly`` folder: its summary plus what its tlogs show."""
    s = json.loads((folder / "summary.json").read_text())
    all_tracks = tracks(folder, GeodeticOrigin(*s["origin"]))
    d, t, pair = closest_pair(all_tracks)
    air = closest_pair(all_tracks, above=AIRBORNE)
    silences = [longest_silence(p)[1] for p in sorted(folder.glob("drone*.tlog"))]
    return {"formed": s["formed"], "time_to_form_s": s["time_to_form_s"], "final_hd_m": s["final_hd_m"],
            "collisions": s["collisions"], "min_separation_m": s["min_separation_m"],
            "reformed_s": [d["recovery_s"] for d in s["dropouts"] if d["reason"] == "dropped"],
            "failsafes": [f["reason"] for f in s["failsafes"]], "late_decisions_braked": s["late_decisions_braked"],
            "closest_pair_m": round(d, 3), "closest_pair_t_s": t, "closest_pair": pair,
            "closest_airborne_m": round(air[0], 3), "closest_airborne_t_s": air[1], "closest_airborne": air[2],
            "beyond_fence_m": round(beyond_fence(all_tracks, s["fence"]), 2) if s["fence"] else None,
            "longest_silence_s": round(max(silences), 3)}


def collect(runs: Path) -> list[dict]:
    rows = []
    for folder in sorted(p for p in runs.iterdir() if p.is_dir()):
        m = NAME.match(folder.name)
        if not m:
            continue
        kind, flavour, setpoint, rep, timeout = m.groups()
        if kind == "stall":
            if not (folder / "result.json").exists():
                continue
            numbers = json.loads((folder / "result.json").read_text())
        elif (folder / "summary.json").exists():
            numbers = flight(folder)
        else:
            continue
        rows.append({"case": kind, "autopilot": flavour, "setpoint": setpoint, "run": rep,
                     "neighbour_timeout_s": float(timeout or 0.5), **numbers})
    return rows


def _fmt(x, digits=2):
    return "-" if x is None else f"{x:.{digits}f}"


def _spread(values, digits=2, worst=min):
    """``median (worst)`` of numbers."""
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    return f"{statistics.median(values):.{digits}f} ({worst(values):.{digits}f})"


def tables(rows: list[dict]) -> str:
    out = []
    groups = [(f, s) for f in ("px4", "ardupilot") for s in ("accel", "velocity")]
    out.append("| autopilot | setpoint | neighbour timeout (s) | seed | formed | time to form (s) | re-formed after drop-outs (s) | "
               "final HD (m) | collisions | min separation (m) | closest pair in the air, tlogs (m) | closest pair (m) |")
    out.append("|---|---|---:|---|---|---:|---|---:|---:|---:|---:|---:|")
    for (f, s), nt in ((g, nt) for nt in (0.5, 1.5) for g in groups):
        for r in (r for r in rows if r["case"] == "lockstep" and r["autopilot"] == f and r["setpoint"] == s
                  and r["neighbour_timeout_s"] == nt):
            reform = " / ".join("-" if x is None else f"{x:g}" for x in r["reformed_s"])
            out.append(f"| {f} | {s} | {nt:g} | {r['run'][1:]} | {'yes' if r['formed'] else 'no'} | "
                       f"{_fmt(r['time_to_form_s'], 1)} | {reform} | {_fmt(r['final_hd_m'], 3)} | {r['collisions']} | "
                       f"{_fmt(r['min_separation_m'], 3)} | {_fmt(r['closest_airborne_m'], 3)} | "
                       f"{_fmt(r['closest_pair_m'], 3)} |")
    out.append("")
    out.append("| autopilot | setpoint | runs | closest pair in the air (m), median (worst) | closest pair (m), median (worst) | "
               "collisions | beyond the fence (m), median (worst) | failsafes per run | "
               "longest silence (vehicle s), median (worst) |")
    out.append("|---|---|---:|---:|---:|---|---:|---|---:|")
    for f, s in groups:
        rs = [r for r in rows if r["case"] == "overload" and r["autopilot"] == f and r["setpoint"] == s]
        if not rs:
            continue
        fs = ", ".join(f"{len(r['failsafes'])} ({'/'.join(sorted(set(r['failsafes'])))})" for r in rs)
        out.append(f"| {f} | {s} | {len(rs)} | {_spread([r['closest_airborne_m'] for r in rs], 3)} | "
                   f"{_spread([r['closest_pair_m'] for r in rs], 3)} | "
                   f"{', '.join(str(r['collisions']) for r in rs)} | "
                   f"{_spread([r['beyond_fence_m'] for r in rs], 2, max)} | {fs} | "
                   f"{_spread([r['longest_silence_s'] for r in rs], 2, max)} |")
    out.append("")
    out.append("| autopilot | setpoint | neighbour timeout (s) | stall at (policy s) | silent (vehicle s) | its speed at the stall → largest after (m/s) | "
               "closest to it after, in the air (m) | closest pair in the air (m) | closest pair (m) | failsafes |")
    out.append("|---|---|---:|---:|---:|---|---:|---:|---:|---|")
    timeouts = sorted({r.get("neighbour_timeout_s", 0.5) for r in rows if r["case"] == "stall"})
    for (f, s), nt in ((g, nt) for nt in timeouts for g in groups):
        rs = sorted((r for r in rows if r["case"] == "stall" and r["autopilot"] == f and r["setpoint"] == s
                     and r.get("neighbour_timeout_s", 0.5) == nt), key=lambda r: r["at_s"])
        for r in rs:
            v0, vmax = r["victim_speed_m_s"]
            fs = ", ".join(f"drone {x['drone']} {x['reason']}" for x in r["failsafes"]) or "none"
            out.append(f"| {f} | {s} | {nt:g} | {r['at_s']:g} | {r['victim_silent_s']:.2f} | {v0:.2f} → {vmax:.2f} | "
                       f"{r['closest_to_victim_m']:.3f} | {r['closest_airborne_m']:.3f} | {r['closest_pair_m']:.3f} | {fs} |")
        if rs:
            out.append(f"| {f} | {s} | {nt:g} | median (worst) | | | "
                       f"{_spread([r['closest_to_victim_m'] for r in rs], 3)} | "
                       f"{_spread([r['closest_airborne_m'] for r in rs], 3)} | "
                       f"{_spread([r['closest_pair_m'] for r in rs], 3)} | |")
    return "\n".join(out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", type=Path)
    p.add_argument("out", type=Path)
    a = p.parse_args()
    rows = collect(a.runs)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "results.json").write_text(json.dumps(rows, indent=1) + "\n")
    print(tables(rows))


if __name__ == "__main__":
    main()
