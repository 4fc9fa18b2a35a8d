"""How the classical controller's PD gains were chosen: a sweep in ``FormationEnv``.

For each ``(kp, kd)`` the classical controller (``consdecaf.controllers``) flies the same episodes
with and without the simulator's acceleration lag (``EnvConfig.accel_lag`` 0.15 s), unguarded, and
we record success, time to form, new contacts and two overshoots: how far the swarm's centroid
runs past the destination along the travel direction, and the largest Hausdorff distance after
the swarm first formed (above ``formed_tol`` = the formation opened again).

    PYTHONPATH=$PWD python scripts/classical_gains.py --agents 7 --episodes 50 > docs/results/classical/gains.md
"""

from __future__ import annotations

import argparse
import itertools

import torch

from consdecaf.controllers import DEFAULT_ENV, classical_policy
from training.env import EnvConfig, FormationEnv
from training.evaluate import _contacts, evaluation_config


@torch.no_grad()
def sweep_one(kp: float, kd: float, lag: float, agents: int, episodes: int, seed: int) -> dict:
    policy = classical_policy(f"classical:kp={kp},kd={kd}")
    cfg = EnvConfig(**{**DEFAULT_ENV, "agents": (agents, agents), "accel_lag": lag})
    env = FormationEnv(evaluation_config(cfg), num_envs=episodes, seed=seed)
    obs = env.reset(n_agents=agents)
    dest_y = cfg.destination[1]
    past = torch.zeros(episodes)
    reopened = torch.zeros(episodes)
    contacts = torch.zeros(episodes)
    prev = _contacts(env)
    for _ in range(cfg.episode_length):
        accel, message, _, _ = policy.forward(obs)
        obs, _, _, info = env.step(accel, message)
        act = env.state.active
        centroid_y = (env.state.pos[..., 1] * act).sum(-1) / act.sum(-1)
        past = torch.maximum(past, centroid_y - dest_y)
        formed_before = (info["formed_at"] >= 0) & (info["formed_at"] < env.state.t)
        reopened = torch.where(formed_before, torch.maximum(reopened, info["hd"]), reopened)
        now = _contacts(env)
        contacts += (now & ~prev).sum((-1, -2))
        prev = now
    metric, _, centroid_dist, _ = env.formation_metrics()
    success = (metric < cfg.formed_tol) & (centroid_dist < cfg.arrive_tol)
    formed_at = env.state.formed_at
    return {"success": float(success.float().mean()),
            "time_to_form_s": float(formed_at[formed_at >= 0].float().mean() * cfg.dt),
            "contacts": float(contacts.mean()),
            "centroid_past_m": float(past.clamp(min=0).max()),
            "hd_after_formed_m": float(reopened.max())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=7)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=12345)
    parser.add_argument("--kp", default="1,1.5,2,3")
    parser.add_argument("--kd", default="1,1.5,2,3")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"Classical controller, {args.agents} drones, {args.episodes} episodes (seed {args.seed}), "
          f"scenario `consdecaf.controllers.DEFAULT_ENV`, no guard.\n")
    print("| kp | kd | lag (s) | success | time to form (s) | contacts / ep | centroid past destination, max (m) "
          "| HD after first formed, max (m) |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for kp, kd in itertools.product(map(float, args.kp.split(",")), map(float, args.kd.split(","))):
        for lag in (0.0, 0.15):
            r = sweep_one(kp, kd, lag, args.agents, args.episodes, args.seed)
            print(f"| {kp:g} | {kd:g} | {lag:g} | {r['success']:.0%} | {r['time_to_form_s']:.1f} | {r['contacts']:.2f} "
                  f"| {r['centroid_past_m']:.3f} | {r['hd_after_formed_m']:.3f} |", flush=True)


if __name__ == "__main__":
    main()
