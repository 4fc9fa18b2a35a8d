"""Fly the learned formation from Python: start the simulator, one controller per drone, land.

    python examples/fly_formation.py --drones 5 --speedup 5      # the bundled policy

The same mission as ``consdecaf fly`` in a page: the simulator is a child process (any MAVLink
vehicles work: pass their URLs to ``fly`` instead), the link is in-process, logs go to --out.
Each drone's policy sits behind the separation guard, as in ``consdecaf fly`` (``--guard 0``: off).
"""

import argparse
import asyncio

from bridge.fleet import MissionConfig
from bridge.frames import GeodeticOrigin
from bridge.mission import fly
from bridge.sim_process import SimProcess
from consdecaf.policy import load_policy
from consdecaf.safety import SeparationGuard


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="bundled", help="policy file (default: the bundled one)")
    parser.add_argument("--guard", type=float, default=0.4, help="separation to keep, m (0 = no guard)")
    parser.add_argument("--drones", type=int, default=5)
    parser.add_argument("--speedup", type=float, default=5.0)
    parser.add_argument("--seconds", type=float, default=20.0, help="formation flight, vehicle seconds")
    parser.add_argument("--base-port", type=int, default=14580)
    parser.add_argument("--client-port", type=int, default=14540)
    parser.add_argument("--out", default="runs/example-fly")
    args = parser.parse_args()

    def policy_factory():  # one per drone: each keeps its own message state
        policy = load_policy(args.policy)
        policy.guard = SeparationGuard(min_separation=args.guard) if args.guard else None
        return policy

    with SimProcess(args.drones, args.speedup, base_port=args.base_port, client_port=args.client_port) as sim:
        urls = [f"udpin:0.0.0.0:{e['client_port']}" for e in sim.ready["endpoints"]]
        origin = GeodeticOrigin(*sim.ready["origin"])   # the simulator's ENU frame is the swarm's
        summary, _ = asyncio.run(fly(policy_factory, urls, out=args.out, speedup=args.speedup, origin=origin,
                                     mission=MissionConfig(drop_every=0, max_time_s=args.seconds)))
    print({k: summary[k] for k in ("formed", "final_hd_m", "collisions", "min_separation_m",
                                   "distance_to_destination_m")})


if __name__ == "__main__":
    main()
