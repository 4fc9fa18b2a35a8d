"""``consdecaf fly``: the main job — a simulated swarm flies the learned formation over MAVLink.

With no arguments: start ``python -m sitl_sim`` with 8 drones in a child process, fly the bundled
policy over the local link, drop one drone every 100 control periods down to 5, print a live
progress line and a summary, and write logs to ``runs/fly-<timestamp>/``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from .view import add_view_arguments, fly_with_view, view_server


def add_link_arguments(p) -> None:
    g = p.add_argument_group("link")
    g.add_argument("--link", default="local", metavar="URL",
                   help="'local' (in-process, default) or mqtt://[USER:PASS@]HOST[:PORT][/PREFIX] (mqtts:// for TLS)")
    add_broker_arguments(g)
    g.add_argument("--link-range", type=float, default=None, metavar="M",
                   help="radio range (default: the policy's delta_obs)")
    g.add_argument("--link-loss", type=float, default=0.0, metavar="P", help="packet loss probability (default 0)")
    g.add_argument("--link-latency", type=float, default=0.0, metavar="S", help="one-way latency, vehicle s (default 0)")
    g.add_argument("--link-jitter", type=float, default=0.0, metavar="S", help="latency std-dev, vehicle s (default 0)")
    g.add_argument("--neighbour-timeout", type=float, default=0.5, metavar="S",
                   help="forget a neighbour not heard for this long, vehicle s; until then it is seen where its "
                        "last packet puts it, moved on by its velocity (default 0.5)")
    add_link_key_arguments(g)


def add_broker_arguments(g) -> None:
    g.add_argument("--mqtt-username", default=None,
                   help="broker username (overrides the URL's); {id} in it becomes each drone's id, 'relay' for "
                        "the relay, 'observer' for consdecaf observe")
    g.add_argument("--mqtt-password", default=None, help="broker password (overrides the URL's)")
    g.add_argument("--mqtt-tls-ca", default=None, metavar="FILE", help="CA certificate file (enables TLS)")
    g.add_argument("--mqtt-tls-cert", default=None, metavar="FILE", help="client certificate for TLS")
    g.add_argument("--mqtt-tls-key", default=None, metavar="FILE", help="client key for TLS")
    g.add_argument("--mqtt-tls-insecure", action="store_true", help="do not verify the broker's certificate")


def add_link_key_arguments(g) -> None:
    g.add_argument("--link-key", default=None, metavar="HEX",
                   help="swarm link key, 64 hex digits: every link packet is signed (HMAC-SHA256) and "
                        "checked; not the MAVLink --signing-key (default: none, the link is unauthenticated)")
    g.add_argument("--link-key-file", default=None, metavar="FILE", help="read the swarm link key (hex) from FILE")


def add_vehicle_arguments(p) -> None:
    p.add_argument("--policy", default=None, metavar="PATH",
                   help="policy file, or 'classical[:OPTIONS]' for the classical controller (default: the bundled one)")
    p.add_argument("--shape", default=None, metavar="SHAPE",
                   help="formation shape: default (5-8 named, a ring otherwise), ring/circle, grid, wedge, line "
                        "(default: the policy's; docs/formations.md). A learned policy flies what it was trained on; "
                        "only its match or slot hint, and the classical controller, follow the shape")
    p.add_argument("--backend", choices=["pymavlink", "mavsdk"], default="pymavlink",
                   help="MAVLink client library (default pymavlink)")
    p.add_argument("--gcs", default=None, metavar="udpout:HOST:PORT",
                   help="also send every vehicle's telemetry, read-only, to a ground station "
                        "(QGroundControl: udpout:127.0.0.1:14550); nothing it sends reaches a vehicle")
    p.add_argument("--speedup", type=float, default=1.0,
                   help="vehicle seconds per wall second (the simulator's speedup; default 1)")
    p.add_argument("--altitude", type=float, default=2.0, help="formation altitude above home, m (default 2)")
    p.add_argument("--origin", default=None, metavar="LAT,LON,ALT",
                   help="geodetic origin of the shared ENU frame, e.g. -35.363262,149.165237,584 (default: "
                        "the simulator's origin; with --connect the first vehicle's home)")
    # "--origin -35.36,149.16,584" reaches argparse as "--origin=-35.36,..." (consdecaf.cli).
    p.add_argument("--signing-key", default=None, metavar="HEX", help="MAVLink 2 signing secret, 64 hex digits")
    p.add_argument("--connect-timeout", type=float, default=10.0, help="wall s to wait for each vehicle")
    p.add_argument("--lockstep", action="store_true",
                   help="the vehicles wait for the controllers (a `consdecaf sim --lockstep` at --connect; "
                        "`fly` without --connect is in lockstep unless --realtime)")
    p.add_argument("--lockstep-timeout", type=float, default=5.0, metavar="S",
                   help="wall seconds a silent controller holds up the others in lockstep before its vehicle "
                        "takes the offboard-loss failsafe (default 5: longer than this machine's worst stalls "
                        "under load, docs/safety.md)")
    p.add_argument("--fence", default="auto", metavar="auto|off|R|X,Y,R",
                   help="mission geofence checked by every controller: 'auto' (default) a circle around the starts "
                        "and the destination plus --fence-margin, R metres around that centre, X,Y,R in ENU, or off")
    p.add_argument("--fence-margin", type=float, default=5.0, metavar="M", help="margin of the auto fence (default 5)")
    p.add_argument("--fence-ceiling", type=float, default=None, metavar="M",
                   help="fence ceiling above home (default: formation altitude + 3 m)")
    p.add_argument("--setpoint", choices=["auto", "accel", "velocity"], default="auto",
                   help="what each decision is sent as: the acceleration, or the velocity it reaches, which a "
                        "stalled controller's vehicle holds instead of speeding up; auto (default): velocity on "
                        "ArduPilot, acceleration on PX4 (docs/safety.md)")
    p.add_argument("--velocity-lead", type=float, default=0.3, metavar="S",
                   help="ArduPilot velocity setpoints send v + a·S (default 0.3: ArduCopter's shaping then asks for "
                        "about 0.6·a, 0.5 for about a; 0.3 formed where 0.5 did not, docs/autopilots.md)")
    p.add_argument("--guard", type=float, default=0.4, metavar="M",
                   help="separation guard between policy and autopilot (consdecaf.safety): keep M metres to "
                        "every neighbour heard on the link; 0 flies the raw policy (default 0.4)")


def register(sub) -> None:
    p = sub.add_parser("fly", help="fly the learned formation with simulated (or real) MAVLink drones",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--drones", type=int, default=8, help="simulated drones (default 8; ignored with --connect)")
    p.add_argument("--connect", default=None, metavar="URL,...",
                   help="fly these MAVLink endpoints instead of starting the simulator: udpin:HOST:PORT, "
                        "udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or a serial DEVICE[,BAUD] "
                        "(e.g. udpin:0.0.0.0:14540,udpin:0.0.0.0:14541 or tcp:127.0.0.1:5760,tcp:127.0.0.1:5770)")
    p.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4", help="simulator flavour (default px4)")
    p.add_argument("--base-port", type=int, default=None,
                   help="simulator: drone i binds BASE+i (default 14580; beyond 40 drones, after the client ports)")
    p.add_argument("--client-port", type=int, default=14540, help="drone i talks to CLIENT+i (default 14540)")
    add_vehicle_arguments(p)
    add_link_arguments(p)
    p.add_argument("--drop-every", type=int, default=100, help="control periods between drop-outs (0 = none; default 100)")
    p.add_argument("--drop-floor", type=int, default=5, help="drop down to this many drones (default 5)")
    p.add_argument("--realtime", action="store_true",
                   help="free-running simulator (no lockstep): the flight then depends on how busy the machine is; "
                        "the controllers' deadline failsafe holds drones whose decisions come late")
    p.add_argument("--force", action="store_true",
                   help="with --realtime, fly even a speed-up this machine cannot keep (the deadline failsafe "
                        "then holds the drones whose decisions come late)")
    p.add_argument("--inject-decision-delay", type=float, default=0.0, help=argparse.SUPPRESS)  # stress tests
    p.add_argument("--kill", action="append", default=[], metavar="DRONE@SECONDS",
                   help="simulator fault: kill a drone at a simulated time (repeatable)")
    p.add_argument("--max-time", type=float, default=0.0,
                   help="formation flight limit, vehicle s (default: drops + 30 s, and beyond 8 drones "
                        "EnvConfig.for_swarm's extra time)")
    p.add_argument("--seed", type=int, default=0, help="start positions and drop order (default 0)")
    p.add_argument("--out", default=None, help="output folder (default runs/fly-<timestamp>/)")
    p.add_argument("--no-plot", action="store_true", help="skip trajectories.png")
    p.add_argument("--quiet", action="store_true", help="no live progress line")
    add_view_arguments(p)
    p.set_defaults(func=run)


def channel_from_args(args, policy, speedup):
    from consdecaf.cli import CliError
    from bridge.link import ChannelModel

    try:
        return ChannelModel(range_m=args.link_range or policy.delta_obs, loss=args.link_loss,
                            latency_s=args.link_latency, jitter_s=args.link_jitter, time_scale=speedup,
                            seed=args.seed)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def mqtt_options(args) -> dict:
    return dict(username=args.mqtt_username, password=args.mqtt_password, tls_ca=args.mqtt_tls_ca,
                tls_cert=args.mqtt_tls_cert, tls_key=args.mqtt_tls_key, tls_insecure=args.mqtt_tls_insecure)


def connect_urls(text: str) -> list[str]:
    """``--connect``'s comma-separated URLs; a serial ``DEVICE,BAUD`` keeps its baud rate."""
    urls = []
    for part in (p.strip() for p in text.split(",")):
        if part.isdigit() and urls and urls[-1].startswith(("/", "serial:")) and "," not in urls[-1]:
            urls[-1] += "," + part   # /dev/ttyUSB0,57600
        elif part:
            urls.append(part)
    return urls


def signing_key(args):
    from consdecaf.cli import CliError

    if args.signing_key is None:
        return None
    try:
        key = bytes.fromhex(args.signing_key)
    except ValueError:
        key = b""
    if len(key) != 32:
        raise CliError("--signing-key must be 64 hex digits (a 32-byte secret)")
    return key


def link_key(args):
    """The swarm's link key (bytes) or None; CliError for a bad one, or one equal to the MAVLink
    signing key (one secret per protocol: a leak of one must not open the other)."""
    from consdecaf.cli import CliError
    from bridge.link.auth import parse_link_key

    try:
        key = parse_link_key(args.link_key, args.link_key_file)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if key is not None and key == signing_key(args):
        raise CliError("--link-key must differ from --signing-key: use one secret for the link, another for MAVLink")
    return key


def link_words(key) -> str:
    """How the start line names the link's protection."""
    return "signed (HMAC-SHA256, --link-key)" if key else "unauthenticated: no --link-key"


def origin(args):
    from consdecaf.cli import CliError
    from bridge.frames import GeodeticOrigin

    if args.origin is None:
        return None
    try:
        return GeodeticOrigin.parse(args.origin)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def neighbour_timeout(args) -> float:
    from consdecaf.cli import CliError

    if not args.neighbour_timeout > 0:
        raise CliError(f"--neighbour-timeout must be > 0 vehicle seconds, got {args.neighbour_timeout:g}")
    return args.neighbour_timeout


def check_setpoint(args) -> None:
    """CliError for a --setpoint the --backend cannot send, or a --velocity-lead that is no time."""
    from consdecaf.cli import CliError

    if not args.velocity_lead > 0:
        raise CliError(f"--velocity-lead must be > 0 vehicle seconds, got {args.velocity_lead:g}")
    if args.setpoint == "velocity" and args.backend != "pymavlink":
        raise CliError("--setpoint velocity needs --backend pymavlink (MAVSDK's velocity setpoint needs a yaw)")


def check_fleet_size(n: int, policy, what: str) -> None:
    """CliError unless ``n`` drones is a size the policy was trained for (``Policy.fleet_range``)."""
    from consdecaf.cli import CliError

    lo, hi = policy.fleet_range
    if not lo <= n <= hi:
        raise CliError(f"{what} {n} drones, but the policy was trained for {lo} to {hi}; "
                       "fly a fleet in that range or choose another --policy")


def load(args):
    """``(policy_factory, path)``; CliError for a missing or bad file. The classical controller
    gets an agent slot for every drone of ``--drones`` (``load_policy``'s ``fleet``)."""
    from consdecaf.cli import CliError
    from consdecaf.policy import PolicyError, bundled_policy_path, load_policy
    from consdecaf.safety import guard_option

    fleet = None
    if hasattr(args, "drones"):   # consdecaf fly (consdecaf agent flies one drone of a swarm it cannot count)
        fleet = len(connect_urls(args.connect)) if args.connect else args.drones
    try:
        path = Path(args.policy) if args.policy and args.policy != "bundled" else bundled_policy_path()
        base = load_policy(path, shape=args.shape, fleet=fleet)
    except PolicyError as exc:
        raise CliError(str(exc)) from None
    if args.guard < 0:
        raise CliError(f"--guard must be a distance >= 0 (0 = off), got {args.guard}")
    guard = guard_option(args.guard)  # stateless: every drone's policy may share it
    base.guard = guard

    def factory():   # twins: one network, each drone its own message; they decide in one batch
        return base.twin()

    return factory, path


def fence_from_args(args, reach=None):
    """None (off), a Fence, or a function of (start positions, destination) for 'auto' / 'R'.
    ``reach(n)``: how far (m) the formation of n drones reaches from its centre; 'auto' adds it to
    the margin, so that every slot at the destination lies inside the fence."""
    from consdecaf.cli import CliError
    from bridge.fence import Fence

    text = args.fence.strip().lower()
    ceiling = args.fence_ceiling if args.fence_ceiling is not None else args.altitude + 3.0
    if text == "off":
        return None
    try:
        if ceiling <= args.altitude:
            raise ValueError(f"--fence-ceiling {ceiling:g} m is not above the formation altitude {args.altitude:g} m")
        if args.fence_margin < 0:
            raise ValueError(f"--fence-margin must be >= 0, got {args.fence_margin:g}")
        if text == "auto":
            Fence((0.0, 0.0), 1.0, ceiling)   # validate the ceiling now
            def auto(starts, dest):
                slots = reach(len(starts)) if reach is not None and len(starts) >= 2 else 0.0
                return Fence.around([*starts, dest], args.fence_margin + slots, ceiling)

            return auto
        values = [float(v) for v in text.split(",")]
        if len(values) == 1:
            Fence((0.0, 0.0), values[0], ceiling)
            return lambda starts, dest: Fence(Fence.around([*starts, dest], 0.0, ceiling).centre, values[0], ceiling)
        if len(values) == 3:
            return Fence((values[0], values[1]), values[2], ceiling)
        raise ValueError("expected auto, off, R or X,Y,R")
    except ValueError as exc:
        raise CliError(f"--fence: {exc}") from None


def decision_cost_s(policy, n: int, rounds: int = 30) -> float:
    """Median wall seconds per decision of ``n`` twins of ``policy`` deciding in one batch, as
    the drones of one process do (``bridge.batch``), each with ``n - 1`` neighbours in view."""
    import numpy as np

    from consdecaf.policy import step_many

    rng = np.random.default_rng(0)
    twins = [policy.twin() for _ in range(n)]
    r = 0.4 * float(policy.delta_obs)
    size = getattr(policy, "message_size", 0)
    times = []
    for _ in range(rounds):
        nbr_p = [rng.uniform(-r, r, (n - 1, 2)) for _ in range(n)]
        nbr_v = [np.zeros((n - 1, 2))] * n
        msgs = [np.zeros((n - 1, size), np.float32) if size else None] * n
        t = time.perf_counter()
        step_many(twins, [np.zeros(2)] * n, [np.zeros(2)] * n, nbr_p, nbr_v, msgs, (0.0, 10.0))
        times.append((time.perf_counter() - t) / n)
    return float(np.median(times))


def sustainable_speedup(cost_s: float, n: int, dt: float, share: float = 0.5) -> float:
    """The speed-up at which n controllers' decisions take ``share`` of one core."""
    return share * dt / max(n * cost_s, 1e-9)


def scenario_of(policy):
    """The policy's scenario as a ``training.env.EnvConfig``."""
    from training.env import EnvConfig

    env = {k: tuple(v) if isinstance(v, list) else v for k, v in policy.env_config.items()}
    known = set(EnvConfig.__dataclass_fields__)
    return EnvConfig(**{k: v for k, v in env.items() if k in known})


def start_positions(n: int, seed: int, half_width: float = 2.0, min_sep: float = 0.6):
    """Homes uniform in [-w, w]² (the training spawn), at least ``min_sep`` apart; ``half_width``
    grows with the swarm beyond 8 drones as in ``EnvConfig.for_swarm`` (``swarm_scale``)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    pts = []
    while len(pts) < n:
        p = rng.uniform(-half_width, half_width, 2)
        if all(np.hypot(*(p - q)) >= min_sep for q in pts):
            pts.append(p)
    return [tuple(p) for p in pts]


def run(args) -> int:
    import asyncio
    import math
    import sys

    import torch

    from consdecaf.cli import CliError
    from bridge.fleet import MissionConfig
    from bridge.gcs import GcsForward, GcsForwardError
    from bridge.link import LinkError
    from bridge.mission import fly
    from bridge.report import print_summary, progress_printer
    from bridge.sim_process import SimProcess, SimProcessError
    from bridge.vehicle import VehicleError
    from sitl_sim.cli import UsageError, vehicle_base

    from consdecaf.formations import formation_radius
    from training.env import swarm_scale

    torch.set_num_threads(1)
    if args.speedup <= 0:
        raise CliError("--speedup must be > 0 (the bridge paces itself on vehicle time)")
    if args.lockstep_timeout <= 0:
        raise CliError(f"--lockstep-timeout must be > 0 wall seconds, got {args.lockstep_timeout:g}")
    try:
        base_port = vehicle_base(args.client_port, args.drones, args.base_port)
    except UsageError as exc:
        raise CliError(str(exc)) from None
    if args.realtime and args.lockstep:
        raise CliError("--realtime and --lockstep exclude each other")
    lockstep = args.lockstep or not (args.connect or args.realtime)
    check_setpoint(args)
    timeout = neighbour_timeout(args)
    if lockstep and args.backend == "mavsdk":
        raise CliError("--backend mavsdk cannot fly in lockstep (MAVSDK stamps setpoints with its own clock "
                       "and resends them itself); add --realtime")
    if args.gcs and args.backend == "mavsdk":
        raise CliError("--gcs needs --backend pymavlink (MAVSDK does not hand over the vehicle's frames)")
    if args.gcs:
        try:
            GcsForward(args.gcs)
        except GcsForwardError as exc:
            raise CliError(str(exc)) from None
    factory, path = load(args)
    view = view_server(args)
    policy = factory()
    scenario = scenario_of(policy)
    fence = fence_from_args(args, reach=lambda n: formation_radius(n, scenario.spacing, scenario.shape))
    key = signing_key(args)
    lkey = link_key(args)
    home = origin(args)
    if args.connect:
        urls = connect_urls(args.connect)
        check_fleet_size(len(urls), policy, "--connect names")
    else:
        check_fleet_size(args.drones, policy, "--drones asks for")
    n_drones = len(urls) if args.connect else args.drones
    dt = float(policy.env_config.get("dt", 0.1))
    cost = decision_cost_s(factory(), max(n_drones, 2))
    keeps = sustainable_speedup(cost, n_drones, dt)
    if not lockstep and args.speedup > keeps and not args.force:
        raise CliError(f"this machine keeps about {keeps:.1f}x real time for {n_drones} drones (one decision "
                       f"takes {1e3 * cost:.1f} ms here), not --speedup {args.speedup:g} free-running: use "
                       f"--speedup {max(0.1, math.floor(keeps * 10) / 10):g}, or lockstep (drop --realtime)")
    out = Path(args.out or f"runs/fly-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    sim = None
    if not args.connect:
        kills = []
        for k in args.kill:
            try:
                d, at = k.split("@")
                kills.append((int(d), float(at)))
            except ValueError:
                raise CliError(f"--kill expects DRONE@SECONDS, got {k!r}") from None
        extra = ["--lockstep", "--lockstep-timeout", f"{args.lockstep_timeout:g}"] if lockstep else []
        sim = SimProcess(args.drones, args.speedup, args.autopilot, base_port, args.client_port,
                         homes=start_positions(args.drones, args.seed, swarm_scale(scenario, args.drones)[0]),
                         signing_key=args.signing_key,
                         kills=kills, seed=args.seed, extra=extra)
        try:
            sim.start()
        except SimProcessError as exc:
            raise CliError(f"simulator: {exc}") from None
        urls = [f"udpin:0.0.0.0:{e['client_port']}" for e in sim.ready["endpoints"]]
        if home is None:   # the simulator's ENU frame is the swarm's
            from bridge.frames import GeodeticOrigin
            home = GeodeticOrigin(*sim.ready["origin"])
    mission = MissionConfig(drop_every=args.drop_every, drop_floor=args.drop_floor, max_time_s=args.max_time,
                            form_time_s=30.0 + swarm_scale(scenario, len(urls))[1],
                            seed=args.seed, connect_timeout=args.connect_timeout,
                            takeoff_timeout=30.0 / args.speedup + 15.0, land_timeout=30.0 / args.speedup + 15.0)
    pace = (f"lockstep at most {args.speedup:g}x (this machine: about {min(keeps, args.speedup):.1f}x)" if lockstep
            else f"free-running {args.speedup:g}x")
    print(f"fly: {len(urls)} drones, policy {path}, shape {scenario.shape}, link {args.link} ({link_words(lkey)}), backend {args.backend}, "
          f"{pace}, guard {f'{args.guard:g} m' if args.guard else 'off'}, fence {args.fence}, logs in {out}/",
          flush=True)
    progress = None if args.quiet else progress_printer(sys.stdout)

    def notice(text):
        if progress is not None and progress.tty:
            sys.stdout.write("\n")
        print(f"fly: {text}", flush=True)

    try:
        summary, fleet = asyncio.run(fly_with_view(view, fly(
            factory, urls, out=out, speedup=args.speedup, link_url=args.link,
            channel=channel_from_args(args, policy, args.speedup), mqtt_options=mqtt_options(args),
            mission=mission, backend=args.backend, origin=home, signing_key=key,
            altitude=args.altitude, progress=progress, lockstep=lockstep, fence=fence, notice=notice,
            decision_delay_s=args.inject_decision_delay, link_key=lkey, gcs=args.gcs, setpoint=args.setpoint,
            neighbour_timeout_s=timeout, velocity_lead_s=args.velocity_lead,
            lockstep_timeout_s=args.lockstep_timeout,
            observers=[view.observe] if view is not None else ())))
    except (VehicleError, LinkError, GcsForwardError) as exc:
        raise CliError(str(exc)) from None
    finally:
        if progress is not None:
            progress.end()
        if sim is not None:
            sim.stop()
    if sim is not None and sim.lockstep is not None:
        summary["sim_lockstep"] = sim.lockstep
    summary["policy"] = str(path)
    summary["link"] = args.link
    summary["guard_m"] = args.guard
    write_outputs(out, summary, policy, fleet.record, plot=not args.no_plot)
    print_summary(summary, sys.stdout)
    if fleet.outcome == "failsafe":
        print(f"fly: every drone ended in a failsafe ({', '.join(sorted({f['reason'] for f in summary['failsafes']}))})"
              f"; each was held and landed. {'Fly in lockstep (drop --realtime) or at a lower --speedup.' if not lockstep else ''}",
              flush=True)
        return 1
    return 0


def write_outputs(out: Path, summary: dict, policy, record, plot: bool = True) -> None:
    """``summary.json`` (with the sim-to-sim gap of ``policy`` from the same start), ``trajectory.npz``
    and, with ``plot``, ``trajectories.png`` of a recorded mission, each written whole or not at all."""
    import io
    import json

    import numpy as np

    from bridge.report import write_plot

    arrays = record.arrays()
    summary["sim2sim"], arrays["env_hd"] = sim_to_sim(policy, record)
    _write_atomic(out / "summary.json", (json.dumps(summary, indent=2) + "\n").encode())
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    _write_atomic(out / "trajectory.npz", buffer.getvalue())
    if plot:
        write_plot(record, out / "trajectories.png")


def _write_atomic(path: Path, data: bytes) -> None:
    import os

    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def sim_to_sim(policy, record):
    """The same policy from the flight's start in ``FormationEnv``: HD trace and the gap to flight."""
    import math

    import numpy as np

    from training.sim2sim import env_trace

    flight = np.asarray(record.hd, dtype=float)
    if record.start_positions is None or not len(flight) or len(record.start_positions) < 2:   # no env of one
        return {}, np.zeros(0)
    dt = float(policy.env_config.get("dt", 0.1))
    t0 = record.t[0]
    drops = [(int(round((d["t"] - t0) / dt)), int(d["drone"])) for d in record.drops]
    env = env_trace(policy, record.start_positions, len(flight), drops, destination=record.destination)
    tol = record.formed_tol
    end = drops[0][0] if drops else len(flight)

    def first_formed(trace):
        hits = np.nonzero(trace[:end] < tol)[0]
        return None if not len(hits) else round(float(hits[0] + 1) * dt, 2)

    both = np.isfinite(flight) & np.isfinite(env)
    return ({"env_time_to_form_s": first_formed(env), "flight_time_to_form_s": first_formed(flight),
             "env_final_hd_m": round(float(env[-1]), 3),
             "mean_abs_hd_gap_m": round(float(np.abs(flight[both] - env[both]).mean()), 3) if both.any() else math.nan,
             "mean_flight_hd_m": round(float(flight[both].mean()), 3) if both.any() else math.nan,
             "mean_env_hd_m": round(float(env[both].mean()), 3) if both.any() else math.nan},
            env)
