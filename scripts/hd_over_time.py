"""Diagnosis: how a policy's HD evolves over an episode, in `FormationEnv`.

Two views, both over the evaluation protocol's episodes (``training.experiments.common.run_episodes``):

* fixed size (default): median and quartiles of HD at chosen steps, e.g. to see where the time to
  form goes (docs/results/archive/table2_separation_charge/README.md);
* ``--dropout``: the drop-out schedule 8 → 5 as `consdecaf experiment adaptive` flies it, and for
  the first re-form (8 → 7) every failed segment — the HD it reached and when — plus the
  quantiles of the recovery steps of the others (docs/results/distill_bundled_student/README.md).

    python scripts/hd_over_time.py runs/s14/table2_safe/hd_n7/policy.pt --episodes 50 --seed 0
    python scripts/hd_over_time.py runs/s16/table2_match/hd_n7/policy.pt --match-step 40 --size
    python scripts/hd_over_time.py docs/results/archive/distill_dagger/policies/student_dagger_5to8.pt --dropout --episodes 200
"""

from __future__ import annotations

import argparse

import torch

from consdecaf.policy import load_policy
from training.env import EnvConfig
from training.experiments.common import run_episodes

STEPS = (5, 10, 15, 20, 25, 30, 40, 50, 60, 80)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("policy", help="policy file")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=None,
                   help="episode seed (default: 0 fixed size, 2024 with --dropout, as the experiments)")
    p.add_argument("--dropout", action="store_true", help="fly the 8 → 5 drop-out schedule (every 100 steps)")
    p.add_argument("--match-step", type=int, default=0, metavar="T",
                   help="policies with the match hint: at step T, in the episodes not formed by then, do the drones "
                        "hold distinct points, and how far are the two farthest from theirs")
    p.add_argument("--size", action="store_true",
                   help="at each step above, the share of drones whose swarm-size estimate (the one the slot and match "
                        "hints use) is over or under the true size (docs/results/table2/README.md)")
    args = p.parse_args()
    policy = load_policy(args.policy)
    if args.dropout:
        interval = 100
        cfg = EnvConfig(**{**policy.env_config, "agents": (8, 8), "dropout_interval": interval,
                           "dropout_floor": 5, "episode_length": 4 * interval})
        _, _, trace = run_episodes(policy, cfg, args.episodes, 2024 if args.seed is None else args.seed, n_agents=8)
        hd = trace["hd"]
        seg = hd[interval:2 * interval]  # the 7-drone segment, after the first drop-out
        formed = (seg < cfg.formed_tol).any(0)
        failed = (~formed).nonzero().squeeze(-1).tolist()
        print(f"8 -> 7: {len(failed)} of {args.episodes} segments did not re-form within {interval} steps")
        for e in failed:
            s = seg[:, e]
            print(f"  episode {e}: HD {float(hd[interval - 1, e]):.2f} m after the drop-out, lowest "
                  f"{float(s.min()):.2f} m at segment step {int(s.argmin()) + 1}")
        first = (seg < cfg.formed_tol).float().argmax(0)[formed].float() + 1
        q = torch.quantile(first, torch.tensor([0.5, 0.75, 0.9, 0.95]))
        print("recovery steps of the others, median / p75 / p90 / p95: " + " / ".join(f"{v:.1f}" for v in q.tolist()))
        return 0
    n = int(policy.env_config["agents"][0])
    cfg = EnvConfig(**{**policy.env_config, "agents": (n, n)})
    seed = 0 if args.seed is None else args.seed
    _, _, trace = run_episodes(policy, cfg, args.episodes, seed, n_agents=n)
    q = torch.quantile(trace["hd"], torch.tensor([0.25, 0.5, 0.75]), dim=1)
    print(f"{n} drones, HD (m) median [quartiles] at step:")
    print("  " + "  ".join(f"{t}: {q[1, t - 1]:.2f} [{q[0, t - 1]:.2f}-{q[2, t - 1]:.2f}]"
                           for t in STEPS if t <= q.shape[1]))
    formed_at = trace["formed_at"][-1]
    done = formed_at > 0
    if bool(done.any()):
        fq = torch.quantile(formed_at[done].float(), torch.tensor([0.1, 0.25, 0.5, 0.75, 0.9]))
        print(f"formed in {int(done.sum())} of {args.episodes}; step formed p10 / p25 / median / p75 / p90: "
              + " / ".join(f"{v:.1f}" for v in fq.tolist()))
    if args.match_step:
        match_points(policy, cfg, args.episodes, seed, n, args.match_step, formed_at)
    if args.size:
        size_estimates(policy, cfg, args.episodes, seed, n)
    return 0


def fly(policy, cfg, episodes, seed, n, steps, each=None):
    """The evaluation protocol's episodes (as ``run_episodes``) flown for ``steps`` steps, calling
    ``each(t, obs)`` on the observation of every step t = 0 .. steps - 1; returns ``(env, obs)``
    after the last."""
    from training.env import FormationEnv
    from training.evaluate import evaluation_config

    env = FormationEnv(evaluation_config(cfg), num_envs=episodes, seed=seed)
    obs = env.reset(n_agents=n)
    for t in range(steps):
        if each is not None:
            each(t, obs)
        accel, message, _, _ = policy.forward(obs)
        obs, *_ = env.step(accel, message)
    return env, obs


def size_estimates(policy, cfg, episodes, seed, n) -> None:
    """``--size``: how often the drones' swarm-size estimate is wrong, step by step."""
    steps = [t for t in (0,) + STEPS if t < cfg.episode_length]
    rows = []

    def count(t, obs):
        if t in steps:
            with torch.no_grad():
                size = policy.model._swarm_size(obs)[:, :n]
            rows.append(f"{t}: {float((size > n).float().mean()):.0%} over / {float((size < n).float().mean()):.0%} under")

    fly(policy, cfg, episodes, seed, n, steps[-1] + 1, count)
    print(f"swarm-size estimate of the {n} drones, share over / under {n} at step:\n  " + "  ".join(rows))


def match_points(policy, cfg, episodes, seed, n, step, formed_at) -> None:
    """The match-hint diagnosis of ``--match-step`` (the same episodes as ``run_episodes``)."""
    if not policy.model.config.match_hint:
        raise SystemExit("--match-step: this policy has no match hint")
    env, obs = fly(policy, cfg, episodes, seed, n, step)
    with torch.no_grad():
        points = policy.model.own_point(obs)[:, :n]
    late = (formed_at < 0) | (formed_at > step)
    distinct = torch.tensor([len(torch.unique(points[e].round(decimals=3), dim=0)) == n for e in range(episodes)])
    error = (env.state.pos[:, :n] - env.destination - points).norm(dim=-1).sort(-1, descending=True).values
    print(f"step {step}: {int(late.sum())} episodes not formed yet; {int(distinct[late].sum())} of them with "
          f"distinct points; farthest / second farthest drone from its point, median: "
          f"{float(error[late, 0].median()):.2f} / {float(error[late, 1].median()):.2f} m "
          f"(formed episodes: {float(error[~late, 0].median()):.2f} / {float(error[~late, 1].median()):.2f} m)")


if __name__ == "__main__":
    raise SystemExit(main())
