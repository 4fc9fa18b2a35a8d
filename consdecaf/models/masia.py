"""MASIA (Guan et al., 2022), self-supervised information aggregation, adapted to the PPO actor.

Each agent broadcasts an encoding of its observation, ``m(t+1) = F_msg(o_i)``. The receiver
aggregates its own current encoding and its visible neighbours' messages with masked multi-head
attention into ``z_i``; the policy acts on ``[o_i || z_i]``. MASIA's reconstruction objective
trains a decoder to rebuild the joint observation (here the global observation ``o_g``) from
``z_i`` by MSE; the decoder is trained only by that loss, the aggregator by both it and PPO.
(MASIA's future-latent prediction objective is left out.)
"""

from __future__ import annotations

import torch

from consdecaf.observation import Observation

from .base import POLICY_GAIN, FormationModel, MaskedAttention, mlp


class MASIA(FormationModel):
    def __init__(self, n_max, config=None):
        super().__init__(n_max, config)
        c, M, O = self.config, self.learned_size, self.obs_size
        self.message_encoder = mlp(O, c.hidden, M)
        self.aggregator = MaskedAttention(M, M, c.heads)
        self.actor = mlp(O + M, c.hidden, 2, out_gain=POLICY_GAIN)
        self.decoder = mlp(M, c.hidden, n_max * 4)

    def forward(self, obs: Observation, agent_index=None):
        B, A = obs.active.shape
        K, M = self.n_max - 1, self.learned_size
        o = self.encode_observation(obs, agent_index)
        own = self.message_encoder(o)
        att = self.aggregator

        def tokens(layer):
            received = self.project_received(obs, layer.weight) + layer.bias
            return torch.cat([layer(own).unsqueeze(2), received], dim=2).view(B * A, 1 + K, -1)

        z = att.attend(att.w_q(own).view(B * A, -1), tokens(att.w_k), tokens(att.w_v),
                       self.token_mask(obs).view(B * A, 1 + K)).view(B, A, M)
        action_mean = self.actor(torch.cat([o, z], dim=-1))
        return self.finish(obs, action_mean, own, z, self.decoder(z))

    def auxiliary_loss(self, global_estimate, obs):
        # reconstruction of the (scaled) global observation, active agents only
        target = (obs.global_obs.flatten(1) * 0.2).unsqueeze(1)
        err = (global_estimate - target).square().mean(-1)
        act = obs.active.to(err.dtype)
        return (err * act).sum() / act.sum().clamp_min(1.0)

    def auxiliary_parameters(self):
        return list(self.decoder.parameters())
