"""A PettingZoo ``ParallelEnv`` over one episode of ``FormationEnv``, for other MARL libraries.

Agents are named ``drone_0`` .. ``drone_{n-1}``; each observes ``Observation.flat()`` (its own
state and its sorted, padded neighbours, float32) and acts with a 2-D acceleration in
``[-accel_limit, accel_limit]``. All agents share the swarm reward. Dropped-out drones leave
``agents`` (terminated); the episode truncates after ``episode_length`` steps.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from consdecaf.observation import observation_size
from training.env import EnvConfig, FormationEnv


class FormationParallelEnv(ParallelEnv):
    metadata = {"name": "consdecaf_formation_v0", "render_modes": []}

    def __init__(self, n_agents: int = 5, config: EnvConfig | None = None, **overrides):
        overrides.setdefault("agents", n_agents)
        self._env = FormationEnv(config, num_envs=1, **overrides)
        self.n = self._env.config.agents[1]
        if self._env.config.agents[0] != self.n:
            raise ValueError("the PettingZoo wrapper needs a fixed number of agents per episode")
        self.possible_agents = [f"drone_{i}" for i in range(self.n)]
        self.agents: list[str] = []
        limit = self._env.config.accel_limit
        size = observation_size(self._env.n_max)
        self._obs_space = spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)
        self._act_space = spaces.Box(-limit, limit, shape=(2,), dtype=np.float32)

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent):
        return self._obs_space

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent):
        return self._act_space

    def _observations(self, obs) -> dict[str, np.ndarray]:
        flat = obs.flat()[0].numpy().astype(np.float32)
        return {a: flat[self.possible_agents.index(a)] for a in self.agents}

    def reset(self, seed=None, options=None):
        if seed is not None:
            self._env.generator.manual_seed(seed)
        self.agents = list(self.possible_agents)
        obs = self._env.reset(n_agents=self.n)
        return self._observations(obs), {a: {} for a in self.agents}

    def step(self, actions):
        full = torch.zeros(1, self._env.n_max, 2)
        for agent, action in actions.items():
            full[0, self.possible_agents.index(agent)] = torch.as_tensor(np.asarray(action), dtype=torch.float32)
        obs, reward, done, info = self._env.step(full)
        final = info.get("final", info)
        active = self._env.state.active[0] if not bool(done[0]) else None
        rewards = {a: float(reward[0]) for a in self.agents}
        truncated = bool(done[0])
        terms, truncs, infos, observations = {}, {}, {}, self._observations(obs)
        for a in self.agents:
            gone = active is not None and not bool(active[self.possible_agents.index(a)])
            terms[a], truncs[a] = gone, truncated
            infos[a] = {"hd": float(final["hd"][0]), "formed": bool(final["formed"][0]),
                        "collisions": float(final["collisions"][0])}
        self.agents = [a for a in self.agents if not (terms[a] or truncs[a])]
        return observations, rewards, terms, truncs, infos
