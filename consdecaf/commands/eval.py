"""``consdecaf eval CKPT``: the paper's evaluation protocol (50 episodes) for a policy file."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

from consdecaf.cli import CliError
from consdecaf.formations import SHAPES

ROWS = (("return", "mean return", "{:.1f}"), ("success_rate", "success rate", "{:.0%}"),
        ("formed_rate", "formed at some step", "{:.0%}"), ("time_to_form_s", "time to form (s)", "{:.1f}"),
        ("distance_per_agent_m", "distance per agent (m)", "{:.2f}"),
        ("collisions", "collisions / episode", "{:.2f}"), ("collision_steps", "collision pair-steps / episode", "{:.2f}"),
        ("final_hd", "final Hausdorff distance (m)", "{:.3f}"),
        ("final_distance_to_destination", "final centroid error (m)", "{:.2f}"))


def register(sub) -> None:
    parser = sub.add_parser("eval", help="evaluate a policy file (mean return, success, time to form, ...)")
    parser.add_argument("checkpoint", metavar="CKPT", help="policy file (policy.pt, best.pt), a run directory, or 'classical[:OPTIONS]' "
                        "(the classical controller, consdecaf.controllers)")
    parser.add_argument("--episodes", type=int, default=50, help="evaluation episodes (default 50, paper protocol)")
    parser.add_argument("--agents", type=int, default=None,
                        help="active agents (default: the training range); beyond 8 the spawn square and the episode "
                             "grow with the swarm (EnvConfig.for_swarm, docs/formations.md)")
    parser.add_argument("--shape", default=None, choices=SHAPES,
                        help="formation shape (default: the policy's, 'default' for every shipped one: 5-8 named, "
                             "a ring otherwise; docs/formations.md)")
    parser.add_argument("--delta-obs", type=float, default=None, help="override the observation range (m)")
    parser.add_argument("--episode-length", type=int, default=None, metavar="STEPS",
                        help="override the episode length (steps of dt), e.g. to see whether the swarm holds "
                             "at the destination after it arrives")
    parser.add_argument("--accel-lag", type=float, default=None, metavar="S",
                        help="override the acceleration lag time constant (s), e.g. 0.15 as the simulator's cascade")
    parser.add_argument("--spawn-half-width", type=float, default=None, metavar="M",
                        help="override the spawn square's half width (m); with --episode-length, what the "
                             "command line says wins over --agents' scaling")
    parser.add_argument("--seed", type=int, default=12345, help="evaluation seed (default 12345)")
    parser.add_argument("--guard", type=float, default=0.0, metavar="R",
                        help="apply the separation guard (consdecaf.safety) keeping R metres to every "
                             "visible neighbour, as `consdecaf fly --guard R` does (default 0: off)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.set_defaults(func=_run)


def _run(args) -> int:
    import torch

    from consdecaf.policy import PolicyError, load_policy
    from training.env import EnvConfig
    from training.evaluate import evaluate

    torch.set_num_threads(1)
    path = Path(args.checkpoint)
    if path.is_dir():
        path = path / "policy.pt"
    if args.episodes < 1:
        raise CliError(f"--episodes must be >= 1, got {args.episodes}")
    try:
        policy = load_policy(path, shape=args.shape, fleet=args.agents)
    except PolicyError as exc:
        raise CliError(str(exc)) from None
    env = {k: tuple(v) if isinstance(v, list) else v for k, v in policy.env_config.items()}
    if args.episode_length is not None and args.episode_length < 1:
        raise CliError(f"--episode-length must be >= 1, got {args.episode_length}")
    if args.agents is not None and not 2 <= args.agents <= env["n_max"]:
        raise CliError(f"--agents must be between 2 and the policy's n_max={env['n_max']}, got {args.agents}")
    overrides = {k: v for k, v in (("delta_obs", args.delta_obs), ("episode_length", args.episode_length),
                                   ("accel_lag", args.accel_lag), ("spawn_half_width", args.spawn_half_width))
                 if v is not None}
    try:
        env_config = EnvConfig(**env)
        if args.agents is not None:
            env_config = env_config.for_swarm(args.agents)
        env_config = replace(env_config, **overrides)  # what the command line says wins over the rule
    except (TypeError, ValueError) as exc:
        raise CliError(f"{path}: unusable environment config in the policy ({exc})") from None
    from consdecaf.safety import guard_option

    guard = guard_option(args.guard)
    result = evaluate(policy.model, env_config, policy.action_scale, args.episodes, args.agents, seed=args.seed,
                      guard=guard)
    result["policy"] = str(path)
    result["guard_m"] = args.guard
    result["algo"] = policy.algo
    result.update(shape=env_config.shape, spawn_half_width_m=env_config.spawn_half_width,
                  episode_length=env_config.episode_length)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"{path}  ({policy.algo}, agents {result['agents']}, shape {env_config.shape}, delta_obs "
          f"{env_config.delta_obs:g} m, spawn ±{env_config.spawn_half_width:.2f} m, {args.episodes} episodes of "
          f"{env_config.episode_length} steps{f', guard {args.guard:g} m' if guard else ''})")
    for key, label, fmt in ROWS:
        value = result[key]
        print(f"  {label:<32} {'-' if isinstance(value, float) and math.isnan(value) else fmt.format(value)}")
    return 0
