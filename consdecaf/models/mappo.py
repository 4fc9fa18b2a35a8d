"""Plain MAPPO actor: a 2-layer MLP on the local observation o_i, no communication."""

from __future__ import annotations

from consdecaf.observation import Observation

from .base import POLICY_GAIN, FormationModel, mlp


class MAPPOActor(FormationModel):
    uses_messages = False

    def __init__(self, n_max, config=None):
        super().__init__(n_max, config)
        self.actor = mlp(self.obs_size, self.config.hidden, 2, out_gain=POLICY_GAIN)

    def forward(self, obs: Observation, agent_index=None):
        action_mean = self.actor(self.encode_observation(obs, agent_index))
        return self.finish(obs, action_mean, None, None, None)
