"""TarMAC (Das et al., 2019) adapted to the feed-forward PPO actor, and TarMAC + the CE loss.

Each message is ``[signature k (M/4) || value v (3M/4)]``. The receiver forms a query from its own
observation encoding, attends (4 heads, key-padding mask) over the signatures of its own previous
message and its visible neighbours' messages, and aggregates their values into ``c_i``; the policy
state is ``z_i = F([e_i || c_i])``, the action ``μ = executor(z_i)`` and the next message
``[W_k z_i || W_v z_i]``. Without recurrence, the previous step's messages stand in for TarMAC's
recurrent state. ``tarmac_ce`` adds ConsMAC's global estimator on ``c_i`` with the eq. (12) loss;
the estimator is trained only by that loss (the aggregation by both).
"""

from __future__ import annotations

import torch
from torch import nn

from consdecaf.observation import Observation

from .base import POLICY_GAIN, FormationModel, MaskedAttention, consensus_loss, layer_init, mlp


class TarMAC(FormationModel):
    with_ce = False

    def __init__(self, n_max, config=None):
        super().__init__(n_max, config)
        c, M = self.config, self.learned_size
        self.key_size = M // 4
        H = c.hidden
        self.observation_encoder = mlp(self.obs_size, H, H)
        # keys are the signatures, values the rest: attention over signature-tagged messages
        self.attention = MaskedAttention(M, M - self.key_size, c.heads, query_dim=H)
        self.state_encoder = mlp(H + M - self.key_size, H, H, layers=1)
        self.message_head = layer_init(nn.Linear(H, M), 1.0)
        self.executor = layer_init(nn.Linear(H, 2), POLICY_GAIN)
        self.global_estimator = mlp(M - self.key_size, H, n_max * 4) if self.with_ce else None

    def forward(self, obs: Observation, agent_index=None):
        B, A = obs.active.shape
        K, M = self.n_max - 1, self.learned_size
        e = self.observation_encoder(self.encode_observation(obs, agent_index))
        own_msg, _ = self.received_messages(obs)
        att, ks = self.attention, self.key_size
        # keys from the signature part of each message, values from the value part
        w_k = nn.functional.pad(att.w_k.weight[:, :ks], (0, M - ks))
        w_v = nn.functional.pad(att.w_v.weight[:, ks:], (ks, 0))

        def tokens(weight, bias):
            own = nn.functional.linear(own_msg, weight).unsqueeze(2)
            return (torch.cat([own, self.project_received(obs, weight)], dim=2) + bias).view(B * A, 1 + K, -1)

        q = att.w_q(e).view(B * A, -1)
        c = att.attend(q, tokens(w_k, att.w_k.bias), tokens(w_v, att.w_v.bias),
                       self.token_mask(obs).view(B * A, 1 + K)).view(B, A, -1)
        z = torch.tanh(self.state_encoder(torch.cat([e, c], dim=-1)))
        estimate = None
        if self.global_estimator is not None:
            estimate = torch.log_softmax(self.global_estimator(c), dim=-1)
        return self.finish(obs, self.executor(z), self.message_head(z), c, estimate)

    def auxiliary_loss(self, global_estimate, obs):
        return None if global_estimate is None else consensus_loss(global_estimate, obs)

    def auxiliary_parameters(self):
        return list(self.global_estimator.parameters()) if self.global_estimator is not None else []


class TarMACCE(TarMAC):
    with_ce = True
