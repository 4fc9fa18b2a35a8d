"""Shared pieces of the experiments: deterministic episodes with per-step traces, result files."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import torch

from training.env import EnvConfig, FormationEnv
from training.evaluate import _contacts, evaluation_config


@torch.no_grad()
def run_episodes(policy, env_config: EnvConfig, episodes: int, seed: int, n_agents: int | None = None):
    """Fly ``policy`` deterministically for one episode in each of ``episodes`` envs.

    Returns ``(initial positions (E, N, 2), initial active (E, N), trace)`` where ``trace`` maps
    each per-step info key to a ``(T, E)`` tensor, plus ``new_contacts (T, E)``: pairs of drones
    that came closer than ``delta_safe`` at that step and were not in contact the step before.
    """
    T = env_config.episode_length
    env = FormationEnv(evaluation_config(env_config), num_envs=episodes, seed=seed)
    obs = env.reset(n_agents=n_agents)
    init_pos, init_active = env.state.pos.clone(), env.state.active.clone()
    keys = ("metric", "hd", "formed", "collisions", "distance_to_destination", "n_active", "travelled", "formed_at")
    trace = {k: [] for k in (*keys, "new_contacts")}
    prev = _contacts(env)
    policy.model.eval()
    for _ in range(T):
        accel, message, _, _ = policy.forward(obs)  # clipped, and guarded when policy.guard is set
        obs, _, _, info = env.step(accel, message)
        now = _contacts(env)
        trace["new_contacts"].append((now & ~prev).sum((-1, -2)))
        prev = now
        for k in keys:
            trace[k].append(info[k])
    return init_pos, init_active, {k: torch.stack(v) for k, v in trace.items()}


def write_csv(path: str | Path, rows: list[dict]) -> None:
    """Write rows atomically (temporary file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def write_text(path: str | Path, text: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
