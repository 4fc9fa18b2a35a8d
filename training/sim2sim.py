"""Sim-to-sim gap: the same policy from the same start in ``FormationEnv`` and in MAVLink flight.

``env_trace`` replays a flight's conditions in the training environment — the drones' ENU start
positions (at rest), the destination, and the same drop-outs at the same control steps — and
returns the Hausdorff distance to the current shape at every control step, to set beside the
flight's own HD trace (``consdecaf fly`` writes both into ``summary.json``).
"""

from __future__ import annotations

import numpy as np
import torch

from training.env import EnvConfig, FormationEnv


@torch.no_grad()
def env_trace(policy, start_xy, steps: int, drops: list[tuple[int, int]] = (), destination=None) -> np.ndarray:
    """HD per control step ``(steps,)`` of ``policy`` in ``FormationEnv``.

    ``start_xy (n, 2)``: ENU start positions of drones 0..n-1 (agent slots in the same order as
    the flight's drone indices); ``drops``: ``(step, drone)`` pairs, the drone removed just
    before that control step (0-based).
    """
    start = torch.as_tensor(np.asarray(start_xy, dtype=np.float32))
    n = len(start)
    cfg = {**policy.env_config, "agents": (n, n), "dropout_interval": 0, "episode_length": steps + 1}
    if destination is not None:
        cfg["destination"] = tuple(float(v) for v in destination)
    env = FormationEnv(EnvConfig(**cfg), num_envs=1, seed=0)
    positions = torch.zeros(1, env.n_max, 2)
    positions[0, :n] = start
    obs = env.reset(n_agents=n, positions=positions)
    by_step: dict[int, list[int]] = {}
    for step, drone in drops:
        by_step.setdefault(int(step), []).append(int(drone))
    hd = np.full(steps, np.nan)
    message = None
    for t in range(steps):
        if t in by_step:
            drop = torch.zeros(1, env.n_max, dtype=torch.bool)
            drop[0, by_step[t]] = True
            obs = env.deactivate(drop, message)
        accel, message, _, _ = policy.forward(obs)
        obs, _, _, info = env.step(accel, message)
        hd[t] = float(info["hd"][0])
    return hd
