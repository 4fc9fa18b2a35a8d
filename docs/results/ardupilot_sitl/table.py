"""The markdown table of every flight summary in a folder: python table.py summaries/ > table.md"""
import json
import sys
from pathlib import Path

print("| flight | setpoint (lead s) | formed | time to form (s) | re-formed after the drop-out (s) | final HD (m) "
      "| collisions | min separation (m) | failsafes |")
print("|---|---|---|---:|---:|---:|---:|---:|---|")
for f in sorted(Path(sys.argv[1]).glob("*.json")):
    s = json.loads(f.read_text())
    lead = f" ({s.get('velocity_lead_s', 0.5):g})" if s["setpoint"] == "velocity" else ""
    drops = [d for d in s["dropouts"] if d["reason"] == "dropped"]
    back = ", ".join("-" if d["recovery_s"] is None else f"{d['recovery_s']:g}" for d in drops) or "(none)"
    fs = ", ".join(sorted({x["reason"] for x in s["failsafes"]})) or "none"
    print(f"| {f.stem} | {s['setpoint']}{lead} | {'yes' if s['formed'] else 'no'} | "
          f"{'-' if s['time_to_form_s'] is None else s['time_to_form_s']} | {back} | {s['final_hd_m']:.3f} | "
          f"{s['collisions']} | {s['min_separation_m']} | {fs} |")
