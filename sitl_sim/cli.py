"""Command line of the simulator, shared by ``python -m sitl_sim`` and ``consdecaf sim``.

This module imports only the standard library at import time, so ``consdecaf --help`` stays
instant; the simulator itself loads inside :func:`run`.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys


class UsageError(Exception):
    """A bad argument or an unusable port: one line for the user."""


#: PX4 SITL's ports: vehicle i binds 14580+i and talks to its offboard client on 14540+i
PX4_VEHICLE_BASE, PX4_CLIENT_BASE = 14580, 14540


def vehicle_base(client_base: int, drones: int, base: int | None = None) -> int:
    """The first vehicle port for ``drones`` drones whose clients use ``client_base + i``:
    ``base`` as given, else 40 above the clients' (PX4 SITL's 14580 against 14540) while the two
    ranges fit, and right after the clients' range beyond 40 drones. UsageError where a given
    ``base`` makes the ranges overlap."""
    if base is None:
        return client_base + max(PX4_VEHICLE_BASE - PX4_CLIENT_BASE, drones)
    if base < client_base + drones and client_base < base + drones:
        raise UsageError(f"{drones} drones need the ports {base}..{base + drones - 1} (--base-port) and "
                         f"{client_base}..{client_base + drones - 1} (--client-port), which overlap: move one, "
                         f"e.g. --base-port {client_base + drones}")
    return base


def _kill(text: str) -> tuple[int, float]:
    try:
        drone, at = text.split("@")
        return int(drone), float(at)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected DRONE@SECONDS (e.g. 3@20), got {text!r}")


def _homes(text: str) -> list:
    try:
        return [tuple(float(v) for v in pair.split(",")) for pair in text.split(";") if pair.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'x,y;x,y;...' in metres, got {text!r}")


def _gcs_port(text: str) -> int | None:
    if text.strip().lower() in ("0", "off", "none"):
        return None
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 0 < port <= 65535:
        raise argparse.ArgumentTypeError(f"expected a UDP port 1..65535, or 0 / off, got {text!r}")
    return port


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--drones", type=int, default=1, help="number of drones (default 1)")
    parser.add_argument("--speedup", type=float, default=1.0,
                        help="simulated seconds per wall second (default 1; 0 = as fast as possible)")
    parser.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4",
                        help="MAVLink flavour (default px4)")
    parser.add_argument("--base-port", type=int, default=None,
                        help="drone i binds UDP BASE+i (default 14580 as PX4 SITL; beyond 40 drones, "
                             "right after the client ports)")
    parser.add_argument("--client-port", type=int, default=PX4_CLIENT_BASE,
                        help="drone i sends to CLIENT_HOST:CLIENT+i (default 14540, PX4 SITL)")
    parser.add_argument("--client-host", default="127.0.0.1", help="where telemetry goes (default 127.0.0.1)")
    parser.add_argument("--bind-host", default="0.0.0.0", help="address the drones bind (default 0.0.0.0)")
    parser.add_argument("--tcp", nargs="?", type=int, const=5760, default=None, metavar="BASE",
                        help="serve drone i on TCP BASE+10*i like ArduPilot SITL (BASE default 5760) "
                             "instead of UDP; clients connect with tcp:127.0.0.1:5760, ...")
    parser.add_argument("--gcs-port", type=_gcs_port, default=14550, metavar="PORT",
                        help="every drone also streams to CLIENT_HOST:PORT for a ground station, as PX4 "
                             "multi-vehicle SITL does (default 14550; 0 or off: none; not with --tcp)")
    parser.add_argument("--homes", type=_homes, default=None,
                        help="home positions 'x,y;x,y;...' in metres ENU (default: a grid)")
    parser.add_argument("--home-spacing", type=float, default=1.0, help="grid spacing in metres (default 1)")
    parser.add_argument("--origin", type=lambda s: tuple(float(v) for v in s.split(",")),
                        default=None, help="geodetic origin 'lat,lon,alt' of ENU (0,0,0) (default PX4 Zürich)")
    parser.add_argument("--kill", type=_kill, action="append", default=[], metavar="DRONE@SECONDS",
                        help="kill a drone at a simulated time (repeatable)")
    parser.add_argument("--battery-capacity", type=float, default=None, metavar="MAH",
                        help="battery capacity per drone in mAh (default 250, a Crazyflie)")
    parser.add_argument("--gps-noise", type=float, default=0.0, metavar="M", help="GPS noise std-dev in metres")
    parser.add_argument("--signing-key", default=None, metavar="HEX",
                        help="MAVLink 2 signing secret, 64 hex digits; unsigned commands are rejected")
    parser.add_argument("--allow-unsigned", action="store_true",
                        help="with --signing-key, still accept unsigned messages (e.g. for MAVSDK)")
    parser.add_argument("--lockstep", action="store_true",
                        help="advance only when every controller has answered its vehicle's newest "
                             "GLOBAL_POSITION_INT (a setpoint stamped with its time_boot_ms), from its first "
                             "setpoint until the vehicle disarms; --speedup is then the most it runs")
    parser.add_argument("--lockstep-timeout", type=float, default=5.0, metavar="S",
                        help="wall seconds a controller may stay silent in lockstep before its vehicle takes the "
                             "offboard-loss failsafe (default 5)")
    parser.add_argument("--ekf-delay", type=float, default=None, metavar="S",
                        help="vehicle seconds after boot before a drone has a position estimate: lat/lon 0 "
                             "and arming refused until then (default: 2 for ardupilot, 0 for px4; real "
                             "ArduCopter SITL takes about 39)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--status-period", type=float, default=1.0,
                        help="seconds between status lines (0 = none)")
    parser.add_argument("--json", action="store_true", help="print the ready and status lines as JSON")


def make_simulator(args):
    """Build a Simulator from parsed arguments; bad values raise :class:`UsageError`."""
    from .mavlink.endpoint import PortInUseError
    from .sim import Simulator

    if args.drones < 1:
        raise UsageError("--drones must be at least 1")
    if args.signing_key is not None:
        try:
            key = bytes.fromhex(args.signing_key)
        except ValueError:
            raise UsageError("--signing-key must be hex digits (64 of them, a 32-byte secret)")
        if len(key) != 32:
            raise UsageError(f"--signing-key must be 32 bytes (64 hex digits), got {len(key)} bytes")
    if args.ekf_delay is not None and not (math.isfinite(args.ekf_delay) and args.ekf_delay >= 0):
        raise UsageError(f"--ekf-delay must be >= 0 vehicle seconds, got {args.ekf_delay:g}")
    kwargs = dict(num_drones=args.drones, speedup=args.speedup, autopilot=args.autopilot,
                  vehicle_base=vehicle_base(args.client_port, args.drones, args.base_port),
                  client_base=args.client_port,
                  client_host=args.client_host, bind_host=args.bind_host, gcs_port=args.gcs_port,
                  homes=args.homes, home_spacing=args.home_spacing, signing_key=args.signing_key,
                  allow_unsigned=args.allow_unsigned, battery_mah=args.battery_capacity,
                  gps_noise=args.gps_noise, kills=args.kill, seed=args.seed, tcp_base=args.tcp,
                  lockstep=args.lockstep, lockstep_timeout=args.lockstep_timeout, ekf_delay_s=args.ekf_delay)
    if args.tcp is not None and not 0 < args.tcp <= 65535 - 10 * (args.drones - 1):
        raise UsageError(f"--tcp {args.tcp}: the ports BASE+10*i of {args.drones} drones must lie in 1..65535")
    if args.origin is not None:
        if len(args.origin) != 3:
            raise UsageError("--origin must be 'lat,lon,alt'")
        kwargs["origin"] = args.origin
    try:
        return Simulator(**kwargs)
    except PortInUseError as exc:
        raise UsageError(exc.strerror)
    except ValueError as exc:
        raise UsageError(str(exc))


def _status(sim, as_json: bool) -> None:
    st = sim.state()
    if as_json:
        print(json.dumps({"status": {"time": round(st["time"], 2), "drones": [
            {"id": i, "mode": st["mode"][i], "armed": bool(st["armed"][i]), "dead": bool(st["dead"][i]),
             "enu": [round(v, 2) for v in st["pos"][i].tolist()], "battery": round(float(st["battery"][i]), 3)}
            for i in range(sim.n)]}}), flush=True)
        return
    print(f"t={st['time']:8.1f}s  collisions drone-drone {st['collisions_drone']}, "
          f"ground {int(st['collisions_ground'].sum())}", flush=True)
    for i in range(sim.n):
        x, y, z = st["pos"][i]
        flag = "DEAD " if st["dead"][i] else ("ARMED" if st["armed"][i] else "     ")
        print(f"  drone {i} sys {i + 1}: {st['mode'][i]:<12} {flag} "
              f"enu ({x:6.2f},{y:6.2f},{z:5.2f}) m  battery {100 * st['battery'][i]:3.0f}%", flush=True)


def run(args) -> int:
    """Start the simulator, print the ports and a ready line, run until Ctrl-C / SIGTERM."""
    sim = make_simulator(args)

    def _terminate(signum, frame):
        raise KeyboardInterrupt

    try:
        # SIGINT too: a shell starts background children with SIGINT ignored.
        signal.signal(signal.SIGTERM, _terminate)
        signal.signal(signal.SIGINT, _terminate)
    except ValueError:
        pass  # not the main thread
    try:
        ports = sim.ports()
        host = "127.0.0.1" if args.bind_host in ("0.0.0.0", "") else args.bind_host
        urls = [f"tcp:{host}:{v}" if c is None else f"udpin:0.0.0.0:{c}" for v, c in ports]
        if args.json:
            gcs = sim.endpoints[0].gcs if args.tcp is None else None
            print(json.dumps({"ready": {"drones": sim.n, "autopilot": args.autopilot, "speedup": sim.speedup,
                                        "lockstep": sim.lockstep is not None,
                                        "gcs_port": None if gcs is None else gcs[1],
                                        "origin": [sim.origin.lat, sim.origin.lon, sim.origin.alt],
                                        "endpoints": [{"id": i, "sysid": i + 1, "vehicle_port": v,
                                                       "client_port": c, "connect": url,
                                                       "home_enu": sim.homes[i].tolist()}
                                                      for i, ((v, c), url) in enumerate(zip(ports, urls))]}}),
                  flush=True)
        else:
            gcs = sim.endpoints[0].gcs if args.tcp is None else None
            for i, ((v, c), url) in enumerate(zip(ports, urls)):
                hx, hy, _ = sim.homes[i]
                link = f"TCP {v}" if c is None else f"UDP {v} -> {args.client_host}:{c}"
                print(f"drone {i}: sysid {i + 1}, {link} (connect {url}), home enu ({hx:.2f},{hy:.2f})", flush=True)
            if gcs is not None:
                print(f"ground station: every drone also streams to {gcs[0]}:{gcs[1]} (--gcs-port off: none)",
                      flush=True)
            pace = f"lockstep, at most {sim.speedup:g}x" if sim.lockstep is not None else f"speedup {sim.speedup:g}"
            o = sim.origin   # what every controller of the swarm takes as --origin
            print(f"ready: {sim.n} drones, autopilot {args.autopilot}, {pace}, origin {o.lat:.7f},{o.lon:.7f},{o.alt:g}",
                  flush=True)
        period = args.status_period
        sim.run_forever(on_status=(lambda s: _status(s, args.json)) if period > 0 else None,
                        status_period=period if period > 0 else 1.0)
    except KeyboardInterrupt:
        pass
    finally:
        sim.close()
    if sim.lockstep is not None:
        st = sim.lockstep.stats()
        summary = {"lockstep": st}
        print(json.dumps(summary) if args.json else
              f"lockstep: waited on {st['waits']} ticks ({st['wait_wall_s']:.1f} s wall), "
              f"timeouts per drone {st['timeouts']}", flush=True)
    print("stopped", flush=True)
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sitl_sim",
                                     description="PyBullet quadcopters that speak MAVLink like PX4 SITL.")
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except UsageError as exc:
        print(f"sitl_sim: error: {exc}", file=sys.stderr)
        return 2
