"""What the oracle bound (``consdecaf.metrics.oracle_bound``) costs per swarm, by swarm size and shape.

Each swarm is a uniform spawn of ``EnvConfig.for_swarm(n)`` (the default scenario, spawn ±2 m
grown by sqrt(n / 8) beyond 8 drones); the shape is placed by the oracle itself. Prints, per
(shape, n), the median and largest seconds per swarm, how many came out exact (to ``ORACLE_TOL``)
and the mean largest move:

    python scripts/oracle_cost.py --sizes 8,16,32,64 --swarms 5 [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch

from consdecaf.metrics import ORACLE_TOL, oracle_bound
from training.env import EnvConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="8,16,32,64")
    parser.add_argument("--shapes", default="default,grid")
    parser.add_argument("--swarms", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, metavar="PATH")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    print(f"oracle_bound per swarm (tol {ORACLE_TOL:g} m), load average {os.getloadavg()[0]:.1f}")
    print(f"{'shape':>8} {'n':>3} {'median s':>9} {'max s':>7} {'exact':>6} {'largest move m':>15}")
    for shape in args.shapes.split(","):
        for n in (int(s) for s in args.sizes.split(",")):
            half = EnvConfig().for_swarm(n).spawn_half_width
            gen = torch.Generator().manual_seed(args.seed + n)
            times, exact, moves = [], 0, []
            for _ in range(args.swarms):
                pos = (torch.rand(1, n, 2, generator=gen, dtype=torch.float64) * 2 - 1) * half
                t0 = time.perf_counter()
                bound = oracle_bound(pos, shape=shape)
                times.append(time.perf_counter() - t0)
                exact += int(bound["exact"].item())
                moves.append(float(bound["distance"]))
            row = {"shape": shape, "n": n, "swarms": args.swarms, "median_s": statistics.median(times),
                   "max_s": max(times), "exact": exact, "mean_largest_move_m": statistics.mean(moves),
                   "load_average": os.getloadavg()[0]}
            rows.append(row)
            print(f"{shape:>8} {n:>3} {row['median_s']:>9.3f} {row['max_s']:>7.2f} {exact:>3}/{args.swarms:<2} "
                  f"{row['mean_largest_move_m']:>15.3f}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"tol_m": ORACLE_TOL, "rows": rows}, f, indent=2)
            f.write("\n")


if __name__ == "__main__":
    main()
