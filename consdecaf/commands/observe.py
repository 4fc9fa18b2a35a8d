"""``consdecaf observe``: record a swarm's mission and its summary without flying any drone.

    consdecaf observe --drones 8 --mavlink udpin:0.0.0.0:14550 --origin 47.397742,8.545594,488 \\
        --link mqtt://observer:pw@broker/swarm1 --link-key-file swarm1.key

It listens to every vehicle's telemetry on read-only MAVLink links (the simulator's GCS stream,
``consdecaf sim --gcs-port 14550``, or a ground station's), and to the MQTT link's packets and
roll call, and writes what ``consdecaf fly`` writes of a flight: summary.json (formed, HD,
collisions, closest pair, drop-outs and recovery), trajectory.npz, trajectories.png and a .tlog per
drone. It sends nothing to the vehicles and publishes nothing on the link (docs/fleet.md).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from .fly import add_broker_arguments, add_link_key_arguments


def register(sub) -> None:
    p = sub.add_parser("observe", help="record a swarm's mission without controlling any drone",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--drones", type=int, required=True, help="drones in the swarm: system ids 1..N are drones 0..N-1")
    p.add_argument("--mavlink", default="udpin:0.0.0.0:14550", metavar="URL,...",
                   help="read-only MAVLink links carrying the vehicles' telemetry (default udpin:0.0.0.0:14550, "
                        "a GCS stream); never the controllers' own endpoints")
    p.add_argument("--origin", default=None, metavar="LAT,LON,ALT",
                   help="geodetic origin of the swarm's ENU frame: the agents' --origin (required)")
    p.add_argument("--policy", default=None, metavar="PATH",
                   help="the policy the drones fly, for its mission: destination, tolerances, collision distance, "
                        "spacing, control period (default: the bundled one)")
    p.add_argument("--signing-key", default=None, metavar="HEX",
                   help="MAVLink 2 signing secret: accept only telemetry signed with it")
    g = p.add_argument_group("link (read-only)")
    g.add_argument("--link", default=None, metavar="URL",
                   help="the swarm's MQTT link, mqtt://[USER:PASS@]HOST[:PORT][/PREFIX]: the roll call gives the "
                        "hand-over, the packets the drop-out instants (default: MAVLink only)")
    add_broker_arguments(g)
    add_link_key_arguments(g)
    p.add_argument("--max-time", type=float, default=0.0,
                   help="record this many vehicle s after the hand-over (default 0: until the drones end the mission)")
    p.add_argument("--wait", type=float, default=300.0, help="wall s to wait for the vehicles and the hand-over")
    p.add_argument("--out", default=None, help="output folder (default runs/observe-<timestamp>/)")
    p.add_argument("--no-plot", action="store_true", help="skip trajectories.png")
    p.add_argument("--quiet", action="store_true", help="no live progress line")
    p.set_defaults(func=run)


def run(args) -> int:
    import asyncio
    import sys

    import torch

    from consdecaf.cli import CliError
    from consdecaf.policy import PolicyError, bundled_policy_path, load_policy
    from bridge.fleet import MissionConfig
    from bridge.link import LinkError
    from bridge.link.mqtt import BrokerConfig
    from bridge.link.watch import LinkWatch
    from bridge.mission import policy_mission
    from bridge.observer import GcsStream, Observer
    from bridge.report import print_summary, progress_printer
    from bridge.vehicle import VehicleError
    from .fly import connect_urls, link_key, link_words, mqtt_options, origin, signing_key, write_outputs

    torch.set_num_threads(1)
    if args.drones < 2:
        raise CliError(f"--drones must be at least 2 (a formation), got {args.drones}")
    if args.max_time < 0 or args.wait <= 0:
        raise CliError("--max-time must be >= 0 and --wait > 0")
    home = origin(args)
    if home is None:
        raise CliError("--origin LAT,LON,ALT is required: the same origin the agents fly with")
    try:
        path = Path(args.policy) if args.policy and args.policy != "bundled" else bundled_policy_path()
        policy = load_policy(path)
    except PolicyError as exc:
        raise CliError(str(exc)) from None
    key, lkey = signing_key(args), link_key(args)
    env = policy.env_config
    dt = float(env.get("dt", 0.1))
    mission = policy_mission(env, MissionConfig(max_time_s=args.max_time))
    destination = tuple(env.get("destination", (0.0, 10.0)))
    urls = connect_urls(args.mavlink)
    try:
        watch = LinkWatch(BrokerConfig.from_url(args.link, **mqtt_options(args)), lkey) if args.link else None
    except LinkError as exc:
        raise CliError(str(exc)) from None
    out = Path(args.out or f"runs/observe-{time.strftime('%Y%m%d-%H%M%S')}")
    try:
        stream = GcsStream(urls, args.drones, home, key, tlog_dir=out)   # each .tlog from its first frame
    except VehicleError as exc:
        raise CliError(str(exc)) from None
    out.mkdir(parents=True, exist_ok=True)
    progress = None if args.quiet else progress_printer(sys.stdout)
    observer = Observer(stream, mission, destination, dt, watch, progress)
    print(f"observe: {args.drones} drones on {', '.join(urls)} (read-only), "
          + (f"link {args.link} ({link_words(lkey)}, read-only)" if watch else "no link")
          + f", policy {path}, logs in {out}/", flush=True)

    async def main():
        if watch is not None:
            await watch.start()
        try:
            return await observer.run(args.wait)
        finally:
            if watch is not None:
                await watch.close()

    interrupted = False
    try:
        asyncio.run(main())
    except (VehicleError, LinkError) as exc:
        stream.close()
        raise CliError(str(exc)) from None
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if progress is not None:
            progress.end()
    if observer.t0 is None:   # interrupted before the hand-over: nothing was recorded
        raise KeyboardInterrupt
    summary = observer.summary()
    summary.update(policy=str(path), link=args.link, link_auth=lkey is not None,
                   origin=[home.lat, home.lon, home.alt],
                   mission={"destination": [float(x) for x in destination], "spacing_m": mission.spacing,
                            "formed_tol_m": mission.formed_tol, "arrive_tol_m": mission.arrive_tol,
                            "link_range_m": policy.delta_obs, "dt": dt})
    write_outputs(out, summary, policy, observer.record, plot=not args.no_plot)
    print_summary(summary, sys.stdout)
    print(f"observe: hand-over by {summary['handover']}, outcome {summary['outcome']}"
          + (f", link packets heard {sum(summary['link_heard'].values())}" if watch else ""), flush=True)
    return 130 if interrupted else 0
