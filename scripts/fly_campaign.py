"""Fly `consdecaf fly` under several link settings and seeds; tabulate the summaries.

    python scripts/fly_campaign.py --seeds 0,1,2 --out runs/fly_campaign --table docs/results/flights_bundled/fly_campaign
    python scripts/fly_campaign.py --settings local,mqtt --seeds 0 --mqtt mqtt://localhost:1883/swarm
    python scripts/fly_campaign.py --collect --out runs/fly_campaign --table docs/results/flights_bundled/fly_campaign

Every flight is a real `consdecaf fly` process (simulator child, MAVLink, per-drone controllers);
this script only starts them one after another and reads their `summary.json`. Settings:
``local`` (defaults), ``mqtt`` (through the broker given by ``--mqtt``), ``faulty`` (local link
with 30 % packet loss and 200 ms latency), ``raw`` (local link, separation guard off). Extra arguments after ``--`` go to every flight.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import subprocess
import sys
from pathlib import Path

SETTINGS = {
    "local": [],
    "mqtt": None,  # filled from --mqtt
    "faulty": ["--link-loss", "0.3", "--link-latency", "0.2"],
    "raw": ["--guard", "0"],  # local link, no separation guard: the policy alone
}
COLUMNS = ("setting", "seed", "guard_m", "formed", "time_to_form_s", "env_time_to_form_s", "final_hd_m", "mean_hd_m",
           "sim2sim_gap_m", "collisions",
           "min_separation_m", "distance_to_destination_m", "reformed", "dropouts", "mean_recovery_s",
           "latency_p99_ms", "missed_deadlines", "packet_age_p50_ms", "packet_age_p95_ms")


def row_from(setting: str, seed: int, folder: Path) -> dict:
    summary = json.loads((folder / "summary.json").read_text())
    drops = summary.get("dropouts", [])
    rec = [d["recovery_s"] for d in drops if d.get("recovery_s") is not None]
    gap = summary.get("sim2sim") or {}
    return {"setting": setting, "seed": seed, "guard_m": summary.get("guard_m", 0.0), "formed": summary["formed"],
            "time_to_form_s": summary["time_to_form_s"], "final_hd_m": summary["final_hd_m"], "mean_hd_m": gap.get("mean_flight_hd_m"),
            "env_time_to_form_s": gap.get("env_time_to_form_s"), "sim2sim_gap_m": gap.get("mean_abs_hd_gap_m"),
            "collisions": summary["collisions"], "min_separation_m": summary["min_separation_m"],
            "distance_to_destination_m": summary["distance_to_destination_m"],
            "reformed": f"{len(rec)}/{len(drops)}", "dropouts": len(drops),
            "mean_recovery_s": round(statistics.fmean(rec), 2) if rec else None,
            "latency_p99_ms": summary.get("latency_p99_ms"), "missed_deadlines": summary.get("missed_deadlines"),
            "packet_age_p50_ms": summary.get("packet_age_p50_ms"), "packet_age_p95_ms": summary.get("packet_age_p95_ms")}


def markdown(rows: list[dict]) -> str:
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        lines.append("| " + " | ".join("-" if r[c] is None else str(r[c]) for c in COLUMNS) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--settings", default="local,mqtt,faulty")
    p.add_argument("--seeds", default="0")
    p.add_argument("--mqtt", default="mqtt://localhost:1883/swarm", help="broker URL for the mqtt setting")
    p.add_argument("--out", default="runs/fly_campaign")
    p.add_argument("--table", default=None, help="write TABLE.csv and TABLE.md")
    p.add_argument("--collect", action="store_true",
                   help="fly nothing: tabulate every SETTING-sSEED flight already in --out")
    args = p.parse_args(argv)
    SETTINGS["mqtt"] = ["--link", args.mqtt]
    rows = []
    if args.collect:
        found = sorted((f.name.rsplit("-s", 1), f) for f in Path(args.out).glob("*-s*") if (f / "summary.json").is_file())
        order = {name: k for k, name in enumerate(SETTINGS)}
        for (setting, seed), folder in sorted(found, key=lambda x: (order.get(x[0][0], 99), int(x[0][1]))):
            rows.append(row_from(setting, int(seed), folder))
    for setting in ([] if args.collect else args.settings.split(",")):
        if setting not in SETTINGS:
            p.error(f"unknown setting {setting!r}; choose from {', '.join(SETTINGS)}")
        for seed in (int(s) for s in args.seeds.split(",")):
            folder = Path(args.out) / f"{setting}-s{seed}"
            cmd = [sys.executable, "-m", "consdecaf.cli", "fly", "--seed", str(seed), "--out", str(folder),
                   "--quiet", *SETTINGS[setting], *extra]
            print("$", " ".join(cmd[2:]), flush=True)
            done = subprocess.run(cmd)
            if done.returncode != 0 or not (folder / "summary.json").is_file():
                print(f"flight {setting} seed {seed} failed (exit {done.returncode})", file=sys.stderr)
                continue
            rows.append(row_from(setting, seed, folder))
            print(markdown(rows[-1:]).splitlines()[-1], flush=True)
    if args.table:
        table = Path(args.table)
        table.parent.mkdir(parents=True, exist_ok=True)
        with open(table.with_suffix(".csv"), "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=COLUMNS)
            w.writeheader()
            w.writerows(rows)
        table.with_suffix(".md").write_text(markdown(rows))
    print(markdown(rows))
    return 0 if rows else 1


if __name__ == "__main__":
    raise SystemExit(main())
