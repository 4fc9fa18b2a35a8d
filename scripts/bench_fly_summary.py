"""Medians of ``consdecaf bench fly --json`` runs named ``<side>_<drones>_<i>.json`` in a folder.

    python scripts/bench_fly_summary.py docs/results/benchmarks/fly_at_scale/quiet/ab3

One line per fleet size and side: decisions made (of a full flight's), missed deadlines,
failsafes, p50 / p99 latency, the bridge's share of a CPU, CPU seconds per vehicle second of the
bridge and the simulator, the bridge's CPU milliseconds per decision made, wall and vehicle
seconds of the flight, and each run's load average.
"""

import glob
import json
import statistics as st
import sys


def main(folder: str) -> None:
    for n in (8, 16, 32, 64):
        for side in ("before", "after"):
            rows = []
            for f in sorted(glob.glob(f"{folder}/{side}_{n}_*.json")):
                try:
                    rows.append(json.load(open(f))["results"][0])
                except (ValueError, KeyError, IndexError) as exc:
                    print(f"{f}: not a bench fly result ({exc})")
            if not rows:
                continue

            def med(k):
                return st.median(r[k] for r in rows)

            ms_per_decision = st.median(r["bridge_cpu"] * r["flight_wall_s"] / r["decisions"] * 1e3 for r in rows)
            print(f"n={n} {side:6s} runs={len(rows)} decisions={med('decisions'):.0f}/{rows[0]['expected_decisions']} "
                  f"missed={med('missed_deadlines'):.0f} failsafes={med('failsafes'):.0f} p50={med('p50_ms'):.1f} "
                  f"p99={med('p99_ms'):.1f} bridge_cpu={med('bridge_cpu'):.2f} "
                  f"bridge_cpu/veh_s={med('bridge_cpu_per_vehicle_s'):.3f} sim_cpu/veh_s={med('sim_cpu_per_vehicle_s'):.3f} "
                  f"bridge_ms/decision={ms_per_decision:.2f} wall/veh={med('flight_wall_s'):.2f}/{med('flight_vehicle_s'):.2f} "
                  f"load={[r['load_1min'] for r in rows]}")


if __name__ == "__main__":
    main(sys.argv[1])
