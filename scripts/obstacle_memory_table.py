"""The tables of docs/results/safety/obstacle_memory/README.md from the flights its run.sh made.

    python scripts/obstacle_memory_table.py [runs/obstacle_memory] [docs/results/safety/obstacle_memory]

Reads ``stall_<autopilot>_<setpoint>_at<T>_m<MEMORY>/result.json`` (scripts/stall_one_controller.py)
and ``lockstep_<autopilot>_auto_s<SEED>_m<MEMORY>/summary.json`` (consdecaf fly), copies each into
OUT/summaries/, and prints two markdown tables: the stalled drone's closest neighbour and the
closest pair in the air, per case, with and without the memory; and the quiet mission's outcome.
"""

from __future__ import annotations

import json
import re
import shutil
import statistics
import sys
from pathlib import Path

STALL = re.compile(r"stall_(px4|ardupilot)_(accel|velocity|auto)_at([\d.]+)_m([\d.]+)$")
LOCKSTEP = re.compile(r"lockstep_(px4|ardupilot)_auto_s(\d+)_m([\d.]+)$")


def main() -> None:
    runs = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/obstacle_memory")
    out = Path(sys.argv[2] if len(sys.argv) > 2 else "docs/results/safety/obstacle_memory")
    (out / "summaries").mkdir(parents=True, exist_ok=True)
    stalls: dict[tuple, list] = {}
    quiet = []
    for folder in sorted(runs.iterdir()):
        if m := STALL.match(folder.name):
            if not (folder / "result.json").exists():
                continue
            r = json.loads((folder / "result.json").read_text())
            shutil.copy(folder / "result.json", out / "summaries" / f"{folder.name}.json")
            stalls.setdefault((m[1], m[2], float(m[4])), []).append((float(m[3]), r))
        elif m := LOCKSTEP.match(folder.name):
            if not (folder / "summary.json").exists():
                continue
            s = json.loads((folder / "summary.json").read_text())
            shutil.copy(folder / "summary.json", out / "summaries" / f"{folder.name}.json")
            quiet.append((m[1], int(m[2]), float(m[3]), s))
    print("| autopilot | setpoint flown | obstacle memory (s) | closest to the stalled drone, at 1 / 4 / 7 s (m) "
          "| median (worst) | closest pair in the air, median (worst) | collisions |")
    print("|---|---|---:|---|---:|---:|---|")
    for (ap, sp, mem), rows in sorted(stalls.items(), key=lambda kv: (kv[0][0], kv[0][1], -kv[0][2])):
        rows.sort(key=lambda row: row[0])
        victim = [r["closest_to_victim_m"] for _, r in rows]
        pair = [r["closest_airborne_m"] for _, r in rows]
        flown = sorted({r["setpoint"] for _, r in rows})
        collisions = sum(sum(r["collisions"]) for _, r in rows)
        print(f"| {ap} | {sp}{'' if flown == [sp] else ' (' + '/'.join(flown) + ')'} | {mem:g} "
              f"| {' / '.join(f'{x:.3f}' for x in victim)} | {statistics.median(victim):.3f} ({min(victim):.3f}) "
              f"| {statistics.median(pair):.3f} ({min(pair):.3f}) | {collisions} |")
    print()
    print("| autopilot | seed | obstacle memory (s) | setpoint flown | formed | time to form (s) "
          "| re-formed after drop-outs (s) | final HD (m) | collisions | min separation (m) |")
    print("|---|---:|---:|---|---|---:|---|---:|---:|---:|")
    for ap, seed, mem, s in sorted(quiet, key=lambda q: (q[0], q[1], -q[2])):
        rec = " / ".join("-" if d["recovery_s"] is None else f"{d['recovery_s']:g}"
                         for d in s["dropouts"] if d["reason"] == "dropped")
        print(f"| {ap} | {seed} | {mem:g} | {s['setpoint']} | {'yes' if s['formed'] else 'no'} "
              f"| {s['time_to_form_s']} | {rec} | {s['final_hd_m']:.3f} | {s['collisions']} "
              f"| {s['min_separation_m']:.3f} |")


if __name__ == "__main__":
    main()
