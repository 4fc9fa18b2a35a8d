"""``consdecaf experiment {table2,adaptive,ablate}``: reproduce the paper's Table II and Fig. 5, and
ablate a policy's hand-coded inputs."""

from __future__ import annotations


def register(sub) -> None:
    parser = sub.add_parser("experiment", help="reproduce the paper's experiments into docs/results/")
    exp = parser.add_subparsers(dest="experiment", metavar="NAME", required=True)

    t2 = exp.add_parser("table2", help="Table II: HD vs PTP formation cost, with the oracle bound")
    t2.add_argument("--sizes", default="5,6,7,8", help="swarm sizes (default 5,6,7,8)")
    t2.add_argument("--runs-dir", default="runs/table2", help="where training runs live (reused if present)")
    t2.add_argument("--out", default="docs/results", help="where table2.csv and table2.md go")
    t2.add_argument("--metrics", default="hd,ptp", help="formation metrics (default hd,ptp; none with --policy; one at a time lets two "
                    "processes train side by side into the same --runs-dir)")
    t2.add_argument("--updates", type=int, default=None,
                    help="PPO updates per training run (default: the recipe's, training/experiments/presets/table2.toml)")
    t2.add_argument("--time-budget", type=float, default=None,
                    help="wall-clock seconds per training run, 0 = none (default: the recipe's 600)")
    t2.add_argument("--episodes", type=int, default=50, help="evaluation episodes (paper: 50)")
    t2.add_argument("--seed", type=int, default=0)
    t2.add_argument("--no-train", action="store_true", help="only evaluate existing runs")
    t2.add_argument("--guard", type=float, default=0.0, metavar="M",
                    help="evaluate every policy behind the separation guard keeping M metres, as `consdecaf fly "
                         "--guard M` flies (default 0: off)")
    t2.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a training setting, e.g. env.accel_limit=2.0 or num_envs=128 (repeatable)")
    t2.add_argument("--policy", action="append", default=[], metavar="[LABEL=]POLICY",
                    help="also fly this policy, untrained, in Table II's scenario on the same episodes, as one "
                         "more row (e.g. --policy classical; repeatable). With --metrics none only these rows")
    t2.set_defaults(func=_table2)

    ad = exp.add_parser("adaptive", help="Fig. 5: drop-outs 8 -> 5, Cons-DecAF vs MAPPO-AF")
    ad.add_argument("--consdecaf", default="bundled", help="Cons-DecAF student policy (default: the bundled one)")
    ad.add_argument("--mappo-af", default=None,
                    help="MAPPO-AF student policy (default: the one shipped, mappo_af_5to8.pt; 'none' to leave it out)")
    ad.add_argument("--policy", action="append", default=[], metavar="NAME=PATH",
                    help="fly this policy too, under this name (PATH: a policy file or classical[:OPTIONS]; "
                         "repeatable; instead of or beside the two above)")
    ad.add_argument("--episodes", type=int, default=100)
    ad.add_argument("--interval", type=int, default=100, help="steps between drop-outs (paper: 100)")
    ad.add_argument("--seed", type=int, default=2024)
    ad.add_argument("--guard", type=float, default=0.0, metavar="M",
                    help="fly every policy behind the separation guard keeping M metres, as `consdecaf fly` "
                         "does (default 0: the raw policies)")
    ad.add_argument("--out", default="docs/results")
    ad.set_defaults(func=_adaptive)

    ab = exp.add_parser("ablate", help="a policy with each hand-coded input switched off in turn, beside the "
                        "classical controller")
    ab.add_argument("policy", metavar="POLICY", help="policy file, 'bundled', or 'classical[:OPTIONS]'")
    ab.add_argument("--episodes", type=int, default=200, help="evaluation episodes per row (default 200)")
    ab.add_argument("--agents", default=None, metavar="N[,N...]",
                    help="swarm sizes (default: the policy's training size, or both ends of its range)")
    ab.add_argument("--seed", type=int, default=12345, help="evaluation seed (default 12345)")
    ab.add_argument("--guard", type=float, default=0.4, metavar="M",
                    help="separation of the guarded rows, m (default 0.4, as `consdecaf fly`)")
    ab.add_argument("--out", default="docs/results/ablations", help="where <policy>.md and .json go")
    ab.set_defaults(func=_ablate)


def _parse_set(items):
    import tomllib

    from consdecaf.cli import CliError

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise CliError(f"--set must look like KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = value
    return out


def _table2(args) -> int:
    from pathlib import Path

    from consdecaf.cli import CliError
    from consdecaf.policy import PolicyError
    from training.config import ConfigError
    from training.experiments.table2 import run_table2

    try:
        sizes = tuple(int(s) for s in args.sizes.split(","))
    except ValueError:
        raise CliError(f"--sizes must be comma-separated integers, got {args.sizes!r}") from None
    metrics = () if args.metrics == "none" else tuple(m.strip() for m in args.metrics.split(","))
    if any(m not in ("hd", "ptp") for m in metrics):
        raise CliError(f"--metrics must be hd, ptp, hd,ptp or none, got {args.metrics!r}")
    policies = {}
    for item in args.policy:
        label, sep, spec = item.partition("=")
        if not sep or label.startswith("classical:"):  # no label (a classical spec's options hold '=')
            label, spec = ("classical" if item.startswith("classical") else Path(item).stem), item
        if label in ("hd", "ptp", "oracle") or label in policies:
            raise CliError(f"--policy label {label!r} is taken; name it LABEL=POLICY")
        policies[label] = spec
    if not metrics and not policies:
        raise CliError("--metrics none leaves nothing to evaluate; add --policy POLICY")
    from consdecaf.safety import guard_option

    guard = guard_option(args.guard)
    try:
        run_table2(args.runs_dir, args.out, sizes, metrics, updates=args.updates, time_budget_s=args.time_budget,
                   episodes=args.episodes, seed=args.seed, train=not args.no_train, overrides=_parse_set(args.set),
                   guard=guard, policies=policies)
    except (ConfigError, PolicyError, FileNotFoundError) as exc:
        raise CliError(str(exc)) from None
    print(f"wrote {args.out}/table2.csv and {args.out}/table2.md")
    return 0


def _adaptive(args) -> int:
    from consdecaf.cli import CliError
    from consdecaf.policy import PolicyError
    from training.experiments.adaptive import run_adaptive

    from consdecaf.policy import MAPPO_AF_NAME, bundled_policy_path

    policies = {} if args.policy and args.consdecaf == "bundled" else {"Cons-DecAF": args.consdecaf}
    mappo_af = args.mappo_af
    if mappo_af is None:   # the shipped baseline, unless only --policy was asked for
        try:
            mappo_af = None if args.policy else str(bundled_policy_path(MAPPO_AF_NAME))
        except PolicyError as exc:
            raise CliError(str(exc)) from None
    if mappo_af and mappo_af.lower() != "none":
        policies["MAPPO-AF"] = mappo_af
    for item in args.policy:
        name, sep, path = item.partition("=")
        if not sep or not name.strip():
            raise CliError(f"--policy must look like NAME=PATH, got {item!r}")
        policies[name.strip()] = path
    from consdecaf.safety import guard_option

    guard = guard_option(args.guard)
    try:
        run_adaptive(policies, args.out, args.episodes, args.interval, args.seed, guard=guard)
    except PolicyError as exc:
        raise CliError(str(exc)) from None
    print(f"wrote {args.out}/adaptive.csv, adaptive_summary.md and adaptive.png")
    return 0


def _ablate(args) -> int:
    import shlex
    import sys

    import torch

    from consdecaf.cli import CliError
    from consdecaf.policy import PolicyError
    from training.experiments.ablate import run_ablation, write_ablation

    torch.set_num_threads(1)
    if args.episodes < 1:
        raise CliError(f"--episodes must be >= 1, got {args.episodes}")
    if not args.guard > 0:
        raise CliError(f"--guard must be a separation > 0 m for the guarded rows, got {args.guard}")
    try:
        sizes = [int(s) for s in args.agents.split(",")] if args.agents else None
    except ValueError:
        raise CliError(f"--agents must be comma-separated integers, got {args.agents!r}") from None
    try:
        result = run_ablation(args.policy, args.episodes, sizes, args.seed, args.guard)
    except (PolicyError, ValueError) as exc:
        raise CliError(str(exc)) from None
    command = "consdecaf " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["experiment"] \
        else f"consdecaf experiment ablate {shlex.quote(args.policy)} --episodes {args.episodes}" + \
        (f" --agents {args.agents}" if args.agents else "") + f" --seed {args.seed} --out {args.out}"
    md, js = write_ablation(result, args.out, command)
    print(f"wrote {md} and {js}")
    return 0
