"""Evaluation protocol (paper: 50 episodes): deterministic actions, one batched run of K episodes.

Reported per checkpoint: mean return (the env's unscaled reward, eq. 4), success rate (formed —
metric under ``formed_tol`` — and centroid within ``arrive_tol`` of the destination at the last
step), time to form (first formed step × dt, over episodes that formed), distance flown per agent,
and collisions: the number of times a pair of drones comes closer than ``delta_safe`` (a new
contact; pairs that spawn inside ``delta_safe`` count only once they separate and meet again,
because the uniform spawn puts ~0.4 pairs per 7-drone episode inside 0.3 m before any action).
``collision_steps`` is eq. (3)'s count, pair·steps in contact, for comparison.
"""

from __future__ import annotations

import math
from dataclasses import asdict

import torch

from training.env import EnvConfig, FormationEnv


def _contacts(env) -> torch.Tensor:
    s, c = env.state, env.config
    diff = s.pos.unsqueeze(1) - s.pos.unsqueeze(2)
    close = diff.square().sum(-1) < c.delta_safe ** 2
    close &= s.active.unsqueeze(1) & s.active.unsqueeze(2)
    return torch.triu(close, diagonal=1)


def evaluation_config(cfg: EnvConfig) -> EnvConfig:
    """The environment of the evaluation protocol for ``cfg``: one extra step of episode length, so
    the final state is read before any auto-reset, and the uniform spawn of Table I (training-only
    spawns such as ``spawn_dropout`` are off)."""
    return EnvConfig(**{**asdict(cfg), "episode_length": cfg.episode_length + 1, "spawn_dropout": 0.0})


@torch.no_grad()
def evaluate(model, env_config: EnvConfig | dict, action_scale: float, episodes: int = 50,
             agents: int | None = None, seed: int = 12345, device: str = "cpu", guard=None) -> dict:
    """Run ``episodes`` deterministic episodes; returns the metrics above as plain floats.
    ``guard`` (a ``consdecaf.safety.SeparationGuard``) filters the actions as in flight."""
    cfg = env_config if isinstance(env_config, EnvConfig) else EnvConfig(**env_config)
    T = cfg.episode_length
    env = FormationEnv(evaluation_config(cfg), num_envs=episodes, seed=seed, device=device)
    if agents is not None:
        env.config.agents = (agents, agents)
    obs = env.reset(n_agents=agents)
    ret = torch.zeros(episodes, device=env.device)
    prev = _contacts(env)
    collisions = torch.zeros(episodes, device=env.device)
    collision_steps = torch.zeros(episodes, device=env.device)
    was = model.training
    model.eval()
    for _ in range(T):
        mean, message = model.act(obs)
        accel = (mean * action_scale).clamp(-cfg.accel_limit, cfg.accel_limit)
        if guard is not None:
            accel = guard(obs, accel, cfg.accel_limit)
        obs, reward, _, info = env.step(accel, message)
        ret += reward
        now = _contacts(env)
        collisions += (now & ~prev).sum((-1, -2))
        collision_steps += now.sum((-1, -2))
        prev = now
    model.train(was)
    metric, hd, centroid_dist, _ = env.formation_metrics()
    success = (metric < cfg.formed_tol) & (centroid_dist < cfg.arrive_tol)
    formed_at = env.state.formed_at
    formed = formed_at >= 0
    n_active = env.state.active.sum(-1)
    return {
        "episodes": episodes,
        "agents": agents if agents is not None else list(cfg.agents),
        "return": float(ret.mean()),
        "success_rate": float(success.float().mean()),
        "formed_rate": float(formed.float().mean()),
        "time_to_form_s": float((formed_at[formed].float() * cfg.dt).mean()) if bool(formed.any()) else math.nan,
        "distance_per_agent_m": float((env.state.travelled.sum(-1) / n_active).mean()),
        "collisions": float(collisions.mean()),
        "collision_steps": float(collision_steps.mean()),
        "final_metric": float(metric.mean()),
        "final_hd": float(hd.mean()),
        "final_distance_to_destination": float(centroid_dist.mean()),
    }


def better(new: dict, best: dict | None) -> bool:
    """Best-evaluation order: success rate, then return (which already charges collisions, eq. 4).
    (Fewer collisions as the second key picked motionless early policies while success was 0.)"""
    if best is None:
        return True
    key = lambda m: (m["success_rate"], m["return"])  # noqa: E731
    return key(new) > key(best)
