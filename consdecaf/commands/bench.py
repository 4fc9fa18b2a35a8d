"""``consdecaf bench {env,sim,train,fly,link}``: benchmarks that measure a baseline in the same run."""

from __future__ import annotations

import argparse


def _int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}")
    if not values or any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def register(sub) -> None:
    parser = sub.add_parser("bench", help="benchmarks (printed as ratios against a baseline run alongside)")
    bench = parser.add_subparsers(dest="bench", metavar="WHAT", required=True)

    env = bench.add_parser("env", help="FormationEnv env-steps/s vs VMAS simple_spread")
    env.add_argument("--agents", type=int, default=8, help="active agents per episode (default 8)")
    env.add_argument("--num-envs", type=_int_list, default=[1, 64, 1024, 4096],
                     help="comma-separated batch sizes (default 1,64,1024,4096)")
    env.add_argument("--steps", type=int, default=0,
                     help="steps per size (default: adaptive, about --seconds each)")
    env.add_argument("--seconds", type=float, default=2.0, help="target seconds per measurement")
    env.add_argument("--repeats", type=int, default=3, help="repeats per size; the median is reported")
    env.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    env.add_argument("--no-vmas", action="store_true", help="skip the VMAS baseline")
    env.add_argument("--no-compile", action="store_true", help="skip the torch.compile'd env step")
    env.add_argument("--json", action="store_true", help="print JSON instead of a table")
    env.set_defaults(func=_run_env)

    sim = bench.add_parser("sim", help="sitl_sim real-time factor vs raw PyBullet stepping")
    sim.add_argument("--drones", type=_int_list, default=[8, 32], help="comma-separated fleet sizes")
    sim.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per measurement")
    sim.add_argument("--json", action="store_true", help="print JSON instead of a table")
    sim.set_defaults(func=_run_sim)

    fly = bench.add_parser("fly", help="bridge decision latency (telemetry in -> setpoint out) and missed deadlines")
    fly.add_argument("--drones", type=_int_list, default=[8, 32], help="comma-separated fleet sizes (default 8,32)")
    fly.add_argument("--speedup", type=float, default=5.0, help="simulator speedup (default 5)")
    fly.add_argument("--seconds", type=float, default=10.0, help="vehicle seconds of formation flight per size")
    fly.add_argument("--policy", default=None,
                     help="policy file or 'classical' (default: bundled, else an untrained ConsMAC)")
    fly.add_argument("--schedule", choices=["batched", "per-drone", "both"], default="batched",
                     help="decisions of one loop turn in one forward (batched, default), each drone's alone "
                          "(per-drone), or both, one flight each")
    fly.add_argument("--base-port", type=int, default=None,
                     help="simulator base port (default 16580; beyond 40 drones, after the bridge's ports)")
    fly.add_argument("--client-port", type=int, default=16540, help="bridge base port (default 16540)")
    fly.add_argument("--json", action="store_true", help="print JSON instead of a table")
    fly.set_defaults(func=_run_fly)

    link = bench.add_parser("link", help="packet delivery delay: the MQTT link (broker + relay) vs the local hub")
    link.add_argument("--mqtt", default=None, metavar="URL", help="broker to measure, e.g. mqtt://localhost:1883/bench")
    link.add_argument("--drones", type=int, default=8, help="endpoints, all in range of each other (default 8)")
    link.add_argument("--rate", type=float, default=10.0, help="packets per second per endpoint (default 10: dt 0.1 s)")
    link.add_argument("--seconds", type=float, default=8.0, help="measured seconds per link (default 8)")
    link.add_argument("--json", action="store_true", help="print JSON instead of a table")
    link.set_defaults(func=_run_link)

    train = bench.add_parser("train", help="training agent-samples/s (rollout + update) vs plain MAPPO")
    train.add_argument("--algo", type=lambda t: [a for a in t.split(",") if a], default=["consmac"],
                       help="comma-separated algorithms (default consmac; mappo is always the baseline)")
    train.add_argument("--agents", type=int, default=7, help="active agents (default 7)")
    train.add_argument("--num-envs", type=int, default=32, help="parallel episodes (default 32)")
    train.add_argument("--episode-length", type=int, default=100, help="steps per rollout (default 100)")
    train.add_argument("--hidden", type=int, default=64, help="hidden size (default 64, the CPU preset)")
    train.add_argument("--message-size", type=int, default=64, help="message size (default 64, the CPU preset)")
    train.add_argument("--updates", type=int, default=2, help="timed updates after one warm-up (default 2)")
    train.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    train.add_argument("--repeats", type=int, default=3,
                       help="rounds in which every algorithm is measured in turn; medians are printed (default 3)")
    train.add_argument("--config", default=None, metavar="FILE.toml",
                       help="measure with this training config (e.g. a preset: sizes, relay, per-agent "
                            "critic); overrides --agents, --num-envs, --episode-length, --hidden, --message-size")
    train.add_argument("--json", action="store_true", help="print JSON instead of a table")
    train.set_defaults(func=_run_train)


def _run_env(args) -> int:
    from training.bench import bench_env

    return bench_env(args)


def _run_train(args) -> int:
    from consdecaf.cli import CliError
    from training.bench_train import bench_train
    from training.config import ConfigError

    if args.updates < 1 or args.repeats < 1 or args.threads < 1:
        raise CliError("bench train needs --updates >= 1, --repeats >= 1 and --threads >= 1")
    try:
        return bench_train(args)
    except ConfigError as exc:
        raise CliError(f"--config: {exc}") from None


def _run_sim(args) -> int:
    from sitl_sim.bench import bench_sim

    return bench_sim(args)


def _run_link(args) -> int:
    from consdecaf.cli import CliError
    from bridge.bench import bench_link

    if args.drones < 2 or not args.rate > 0 or not args.seconds > 0:
        raise CliError("bench link needs --drones >= 2, --rate > 0 and --seconds > 0")
    return bench_link(args)


def _run_fly(args) -> int:
    from bridge.bench import bench_fly
    from consdecaf.cli import CliError
    from sitl_sim.cli import UsageError, vehicle_base

    try:
        args.base_port = vehicle_base(args.client_port, max(args.drones), args.base_port)
    except UsageError as exc:
        raise CliError(str(exc)) from None
    return bench_fly(args)
