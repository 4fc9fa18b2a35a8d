"""The flight table of docs/results/classical/README.md from the run folders of ``fly.sh``:

    python docs/results/classical/fly_table.py runs/classical_fly

Per flight, from its ``summary.json`` and HD trace (``trajectory.npz``): time to form; after each
drop-out, the time until the HD to the new shape is under the formed tolerance again (read from
the trace, from 0.3 s after the drop-out: before main's fix of ``recovery_s`` the summary read the
sample taken at the drop-out itself and often said 0); the largest HD once formed, i.e. between each (re-)forming and
the next drop-out (how well the shape is held); collisions, closest approach, final HD.
"""

import json
import pathlib
import sys

import numpy as np

TOL = 0.15

print("| policy | seed | formed (s) | re-formed after drop-outs 1 / 2 / 3 (s) | largest HD once formed (m) "
      "| collisions | min separation (m) | final HD (m) | missed deadlines | decision p50 (ms) |")
print("|---|---:|---:|---|---:|---:|---:|---:|---:|---:|")
for d in sorted(pathlib.Path(sys.argv[1]).iterdir()):
    s = json.loads((d / "summary.json").read_text())
    a = np.load(d / "trajectory.npz")
    t, hd = a["t"] - a["t"][0], a["hd"]
    drops = [drop["t"] for drop in s["dropouts"]]
    starts, ends = [0.0] + [d + 0.3 for d in drops], drops + [t[-1] + 1]  # 0.3 s: the drop takes effect
    rec, held = [], []
    for k, (lo, hi) in enumerate(zip(starts, ends)):
        seg = (t >= lo) & (t < hi)
        back = np.nonzero(seg & (hd < TOL))[0]
        if k:
            rec.append("-" if not len(back) else f"{t[back[0]] - drops[k - 1]:.1f}")
        if len(back):
            held.append(float(np.nanmax(hd[back[0]:np.nonzero(seg)[0][-1] + 1])))
    name, seed = d.name.rsplit("_s", 1)
    print(f"| {name} | {seed} | {s['time_to_form_s'] if s['time_to_form_s'] is not None else '-'} | {' / '.join(rec)} "
          f"| {max(held) if held else float('nan'):.3f} | {s['collisions']} | {s['min_separation_m']:.3f} "
          f"| {s['final_hd_m']:.3f} | {s['missed_deadlines']} | {s['latency_p50_ms']:.1f} |")
