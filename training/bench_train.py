"""``consdecaf bench train``: training throughput, agent-samples/s through rollout + update.

One "agent-sample" is one agent at one step passing once through the network: a rollout step is
one, each PPO epoch over it one more, so an update of ``E`` epochs processes ``(1 + E) x`` the
agent-steps it collected. Every algorithm is printed as a ratio against plain MAPPO measured in
the same run, at the same sizes: with ``--repeats R`` the algorithms take turns R times (MAPPO
first in each round, every measurement on a fresh model), each round gives each its ratio to that
round's MAPPO, and the table shows medians, so a load that changes during the run moves both
sides of a ratio alike.
"""

from __future__ import annotations

import json
import statistics
import time

import torch


def measure(algo: str, agents: int, num_envs: int, hidden: int, message: int, updates: int, threads: int,
            episode_length: int = 100, epochs: int = 5, minibatches: int = 4, seed: int = 0,
            config: dict | None = None) -> dict:
    """Time ``updates`` rollout + update cycles of ``algo``. ``config`` (a training TOML as a dict,
    e.g. a preset) replaces the size arguments with its own fields, per-agent critic included."""
    import math

    from torch import nn

    from consdecaf.models import Critic, build_model
    from training import mappo
    from training.config import config_from_dict
    from training.env import FormationEnv
    from training.rollout import collect

    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    if config is None:
        config = {"num_envs": num_envs, "epochs": epochs, "minibatches": minibatches,
                  "model": {"hidden": hidden, "message_size": message},
                  "env": {"agents": [agents, agents], "episode_length": episode_length}}
    cfg = config_from_dict({**config, "algo": algo})
    env = FormationEnv(cfg.env, num_envs=cfg.num_envs, seed=seed)
    model = build_model(algo, env.n_max, cfg.model)
    critic = Critic(env.state_size, cfg.model.hidden, env.n_max if env.per_agent_reward else None)
    log_std = nn.Parameter(torch.full((2,), math.log(cfg.sigma_start)))
    optimizer = torch.optim.Adam([*model.parameters(), *critic.parameters(), log_std], lr=cfg.lr)
    norm = mappo.ValueNorm()
    sigma = lambda: log_std.exp()  # noqa: E731
    rollout_s = update_s = 0.0
    for i in range(updates + 1):  # the first update warms up and is not timed
        t0 = time.perf_counter()
        steps, _ = collect(env, model, critic, sigma().detach(), cfg.action_scale, cfg.reward_scale)
        t1 = time.perf_counter()
        mappo.update(model, critic, optimizer, steps, cfg, sigma, norm)
        t2 = time.perf_counter()
        if i:
            rollout_s += t1 - t0
            update_s += t2 - t1
    mean_agents = sum(cfg.env.agents) / 2
    agent_steps = updates * cfg.env.episode_length * cfg.num_envs * mean_agents
    return {"algo": algo, "agents": mean_agents, "num_envs": cfg.num_envs, "hidden": cfg.model.hidden,
            "message_size": cfg.model.message_size, "threads": threads,
            "rollout_s_per_update": rollout_s / updates, "update_s_per_update": update_s / updates,
            "agent_steps_per_s": agent_steps / (rollout_s + update_s),
            "agent_samples_per_s": agent_steps * (1 + cfg.epochs) / (rollout_s + update_s),
            "parameters": sum(p.numel() for p in model.parameters())}


def bench_train(args) -> int:
    algos = list(dict.fromkeys(["mappo", *args.algo]))
    config = None
    if args.config:
        from training.config import load_toml

        config = load_toml(args.config)
    repeats = args.repeats
    rounds = [[measure(a, args.agents, args.num_envs, args.hidden, args.message_size, args.updates, args.threads,
                       episode_length=args.episode_length, config=config) for a in algos] for _ in range(repeats)]
    for run in rounds:
        for r in run:
            r["ratio_vs_mappo"] = r["agent_samples_per_s"] / run[0]["agent_samples_per_s"]
            r["update_cost_vs_mappo"] = r["update_s_per_update"] / run[0]["update_s_per_update"]
    results = [summarise([run[i] for run in rounds]) for i in range(len(algos))]
    if args.json:
        print(json.dumps(results, indent=2))
        return 0
    if config is not None:
        print(f"training throughput: config {args.config}, {args.threads} thread(s)")
    else:
        print(f"training throughput: {args.agents} agents, {args.num_envs} envs x {args.episode_length} steps, "
              f"hidden {args.hidden}, message {args.message_size}, {args.threads} thread(s), 5 epochs x 4 minibatches")
    if repeats > 1:
        print(f"medians of {repeats} rounds; ratios against the MAPPO of the same round (min-max in brackets)")
    print(f"{'algo':<14}{'params':>9}{'rollout s':>11}{'update s':>10}{'agent-samples/s':>17}{'vs mappo':>10}"
          f"{'update cost':>13}")
    for r in results:
        spread = ""
        if repeats > 1:
            ratios = [x["ratio_vs_mappo"] for x in r["rounds"]]
            spread = f"  [{min(ratios):.2f}-{max(ratios):.2f}]"
        print(f"{r['algo']:<14}{r['parameters']:>9}{r['rollout_s_per_update']:>11.2f}{r['update_s_per_update']:>10.2f}"
              f"{r['agent_samples_per_s']:>17,.0f}{r['ratio_vs_mappo']:>9.2f}x{r['update_cost_vs_mappo']:>12.2f}x"
              f"{spread}")
    return 0


def summarise(rounds: list[dict]) -> dict:
    """One algorithm over the rounds: its fields, the timings and ratios as medians, and every
    round as measured under ``rounds``."""
    timed = ("rollout_s_per_update", "update_s_per_update", "agent_steps_per_s", "agent_samples_per_s",
             "ratio_vs_mappo", "update_cost_vs_mappo")
    out = {**rounds[0], **{k: statistics.median(r[k] for r in rounds) for k in timed}}
    out["rounds"] = [{k: r[k] for k in timed} for r in rounds]
    return out
