"""``consdecaf agent``: ONE drone's controller as its own process (its companion computer).

    consdecaf agent --id 3 --connect udpin:0.0.0.0:14543 --link mqtt://broker.local

It connects to its own vehicle only, takes off, flies the policy with what the link delivers
for ``--duration`` vehicle seconds (or until Ctrl-C), then lands. Several agents on different
machines form one swarm through the broker and a ``consdecaf link-relay``: give each the same
``--origin`` and ``--swarm N``, so that all hold after take-off until every drone is up, then
hand over together (docs/fleet.md).
"""

from __future__ import annotations

import argparse

from .fly import add_link_arguments, add_vehicle_arguments


def register(sub) -> None:
    p = sub.add_parser("agent", help="run one drone's controller as its own process",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--id", type=int, required=True, help="this drone's index in the swarm (0-based)")
    p.add_argument("--connect", required=True, metavar="URL", help="its MAVLink endpoint, e.g. udpin:0.0.0.0:14540")
    add_vehicle_arguments(p)
    add_link_arguments(p)
    p.add_argument("--relay", action="store_true", help="also run the MQTT range relay in this process")
    p.add_argument("--duration", type=float, default=60.0, help="formation flight, vehicle s (default 60)")
    p.add_argument("--swarm", type=int, default=1, metavar="N",
                   help="the swarm has N drones, one per agent: hold after take-off until all N have announced "
                        "themselves on the MQTT link (roll call), then hand over together (default 1: at once)")
    p.add_argument("--swarm-timeout", type=float, default=120.0, metavar="S",
                   help="wall seconds to wait for the roll call before landing (default 120)")
    p.add_argument("--drop-at", type=float, default=None, metavar="S",
                   help="drop out S vehicle seconds after the hand-over: stop publishing and land (default: never)")
    p.add_argument("--out", default=None, help="folder for this drone's JSONL log and .tlog (default none)")
    p.add_argument("--seed", type=int, default=0, help="link loss/jitter draws")
    p.set_defaults(func=run)


def run(args) -> int:
    import asyncio

    import torch

    from consdecaf.cli import CliError
    from bridge.fleet import MissionConfig
    from bridge.link import LinkError
    from bridge.mission import fly
    from bridge.vehicle import VehicleError
    from .fly import (channel_from_args, check_setpoint, fence_from_args, link_key, link_words, load, mqtt_options,
                      neighbour_options, origin, signing_key)

    torch.set_num_threads(1)
    if args.id < 0:
        raise CliError("--id must be >= 0")
    if args.speedup <= 0:
        raise CliError("--speedup must be > 0")
    if args.lockstep_timeout <= 0:
        raise CliError(f"--lockstep-timeout must be > 0 wall seconds, got {args.lockstep_timeout:g}")
    mqtt = args.link.startswith(("mqtt://", "mqtts://"))
    if mqtt and args.origin is None:
        # each agent would place the swarm around its own home: every drone at (0, 0)
        raise CliError("an agent on the MQTT link needs --origin LAT,LON,ALT, the same for every drone of the "
                       "swarm (consdecaf sim prints its origin), so that all share one frame")
    if args.swarm < 1 or args.swarm_timeout <= 0:
        raise CliError("--swarm must be >= 1 and --swarm-timeout > 0")
    if args.swarm > 1 and not mqtt:
        raise CliError(f"--swarm {args.swarm} waits for the other drones on the link: use --link mqtt://...")
    if args.drop_at is not None and not 0 < args.drop_at < args.duration:
        raise CliError(f"--drop-at must lie between 0 and --duration ({args.duration:g}) vehicle s")
    check_setpoint(args)
    neighbours = neighbour_options(args)
    factory, path = load(args)
    policy = factory()
    lkey = link_key(args)
    mission = MissionConfig(drop_every=0, max_time_s=args.duration, hold_s=float("inf"),
                            connect_timeout=args.connect_timeout,
                            drops=((args.id, args.drop_at),) if args.drop_at is not None else (),
                            takeoff_timeout=30.0 / args.speedup + 15.0, land_timeout=30.0 / args.speedup + 15.0)
    print(f"agent {args.id}: {args.connect}, policy {path}, link {args.link} ({link_words(lkey)})", flush=True)
    try:
        summary, fleet = asyncio.run(fly(
            factory, [args.connect], out=args.out, speedup=args.speedup, link_url=args.link,
            channel=channel_from_args(args, policy, args.speedup), mqtt_options=mqtt_options(args),
            relay=args.relay, mission=mission, backend=args.backend, origin=origin(args),
            signing_key=signing_key(args), altitude=args.altitude, ids=[args.id], lockstep=args.lockstep,
            fence=fence_from_args(args), notice=lambda text: print(f"agent {args.id}: {text}", flush=True),
            link_key=lkey, swarm=args.swarm, roll_call_timeout_s=args.swarm_timeout, setpoint=args.setpoint,
            **neighbours, velocity_lead_s=args.velocity_lead))
    except (VehicleError, LinkError) as exc:
        raise CliError(str(exc)) from None
    a = fleet.agents[0]
    print(f"agent {args.id}: {a.decisions} decisions, heard {a.link.received} packets, "
          f"latency p50 {summary['latency_p50_ms']} ms, missed deadlines {summary['missed_deadlines']}, "
          f"link packets rejected {a.link.gate.total}"
          + (f", failsafe {a.failsafe['reason']}" if a.failsafe else ""), flush=True)
    return 0
