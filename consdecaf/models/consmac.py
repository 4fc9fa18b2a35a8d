"""ConsMAC (paper Sec. III-A): a Consensus Establishment (CE) module and a Policy Execution (PE) module.

CE, parameters Ψ = [ψ_D, ψ_M, ψ_A, ψ_E]:
    Φ_d      = distance_encoder(d)                       one linear layer on the neighbour distance
    m'_i0    = memory_updater([m_i0(t) || o_i])          eq. (7)
    E_m      = [m'_i0 || Φ_0, m_i1 || Φ_d1, ...]         eq. (8), itself + visible neighbours
    h_i      = MultiHead(E_m, E_m, E_m)                  eqs. (9)-(10), 4 heads, key-padding mask
    ê_i      = global_estimator(h_i)                     eq. (11), a log-softmax over n_max*4 entries
PE, parameters Θ = [θ_O, θ_W, θ_E]:
    E_o, w   = observation_encoder(o_i), weight_encoder(o_i)     eq. (13)
    m(t+1)   = E_o + w * h_i                                     eq. (14)
    μ_i      = executor(m(t+1))                                  eq. (15), one linear layer

"The PPO loss doesn't backpropagate to the CE module": the PE sees ``h.detach()``, so only the CE
loss (eq. 12) trains Ψ. ``consmac_no_ce`` is the ablation without the CE loss: no estimator, and
the PPO loss trains the whole network end to end (otherwise Ψ would never be trained at all).
The weight ``w`` goes through a sigmoid: the message is fed back every step, and an unbounded
weight let messages grow without limit over an episode.
"""

from __future__ import annotations

from dataclasses import replace

import torch
from torch import nn

from consdecaf.observation import Observation

from .base import (POLICY_GAIN, FormationModel, MaskedAttention, ModelConfig, consensus_loss, layer_init, mlp,
                   whole_swarms)


class ConsMAC(FormationModel):
    with_ce = True

    def __init__(self, n_max: int, config: ModelConfig | None = None):
        super().__init__(n_max, config)
        c, M, O = self.config, self.learned_size, self.obs_size
        # --- Consensus Establishment module
        self.distance_encoder = layer_init(nn.Linear(1, c.distance_code), 1.0)
        self.memory_updater = mlp(M + O, c.hidden, M)
        self.attention = MaskedAttention(M + c.distance_code, M, c.heads)
        self.global_estimator = mlp(M, c.hidden, n_max * 4) if self.with_ce else None
        # --- Policy Execution module
        self.observation_encoder = mlp(O, c.hidden, M)
        self.weight_encoder = mlp(O, c.hidden, 1)
        self.executor = layer_init(nn.Linear(M, 2), POLICY_GAIN)

    def ce_module(self) -> list[nn.Module]:
        return [self.distance_encoder, self.memory_updater, self.attention, self.global_estimator]

    def forward(self, obs: Observation, agent_index: torch.Tensor | None = None):
        return self._outputs(obs, agent_index)

    def act(self, obs: Observation, agent_index: torch.Tensor | None = None):
        """``forward``'s action mean and message, without the global estimate (which only the CE
        loss reads)."""
        mean, message, _, _ = self._outputs(obs, agent_index, estimate=False)
        return mean, message

    def train_outputs(self, obs: Observation):
        """``forward``'s action mean and global estimate, without the message and ``h`` (which the
        update's losses do not read)."""
        mean, _, _, estimate = self._outputs(obs, message=False)
        return mean, estimate

    def _outputs(self, obs: Observation, agent_index: torch.Tensor | None = None, message: bool = True,
                 estimate: bool = True):
        """``forward``; ``message`` False leaves out the message and ``h`` (None), ``estimate`` False
        the global estimate: the same numbers for what is computed."""
        o = self.encode_observation(obs, agent_index)  # (B, A, O)
        frozen = obs.derived.get("h") if obs.derived is not None and agent_index is None else None
        if frozen is not None:  # ``freeze_auxiliary``: the CE module's output, computed once
            h, global_estimate = frozen, None
        else:
            h = self._aggregate(obs, o)
            global_estimate = None
            if estimate and self.global_estimator is not None:
                global_estimate = torch.log_softmax(self.global_estimator(h), dim=-1)  # eq. (11)
        # PE: eqs. (13)-(15); the PPO loss stops at h when the CE loss trains the CE module
        h_pe = h.detach() if self.with_ce else h
        w = torch.sigmoid(self.weight_encoder(o))
        if not message:  # eq. (15) of eq. (14) without the message: see ``_action_mean``
            return self.finish(obs, self._action_mean(o, w, h_pe), None, None, global_estimate)
        next_message = self.observation_encoder(o) + w * h_pe  # eq. (14)
        action_mean = self.executor(next_message)  # eq. (15)
        return self.finish(obs, action_mean, next_message, h, global_estimate)

    def _action_mean(self, o: torch.Tensor, w: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """``executor(observation_encoder(o) + w h)`` without the message: both the executor and the
        encoder's output layer are linear, so ``W_e (W_3 y + b_3 + w h) + b_e = (W_e W_3) y +
        (W_e b_3 + b_e) + w (W_e h)`` (``y`` the encoder's last hidden layer), two outputs per
        product where the message has ``M``."""
        *hidden, out = self.observation_encoder
        ex = self.executor
        y = nn.Sequential(*hidden)(o)
        return (nn.functional.linear(y, ex.weight @ out.weight, ex.weight @ out.bias + ex.bias)
                + w * nn.functional.linear(h, ex.weight))

    def _aggregate(self, obs: Observation, o: torch.Tensor) -> torch.Tensor:
        """``h (B, A, M)``, eqs. (7)-(10): the memory updater, then the attention."""
        B, A = obs.active.shape
        mem = self.memory_updater(torch.cat([self._own_message(obs), o], dim=-1))  # eq. (7)
        return self._attend(obs, mem).view(B, A, self.learned_size)

    def _own_message(self, obs: Observation) -> torch.Tensor:
        """``m_i0 (B, A, M)``: the learned part of the own previous message, zero in inactive slots;
        ``received_messages`` without the neighbours' copies, which ``_attend`` reads itself."""
        if obs.own_message is None:  # the first step, or a caller that sends none: silence
            return obs.own.new_zeros(*obs.active.shape, self.learned_size)
        return obs.own_message[..., :self.learned_size] * obs.active.unsqueeze(-1).to(obs.own.dtype)

    def freeze_auxiliary(self, obs: Observation, chunk: int = 512) -> Observation:
        """``obs`` with the CE module's ``h`` computed once (no grad) into ``derived``, for the
        epochs of an update after the CE loss stops (``TrainConfig.ce_epochs``): the PE sees ``h``
        detached anyway, so with the CE parameters fixed its inputs are the same numbers, and each
        later minibatch runs only the PE. ``consmac_no_ce`` trains the CE end to end: unchanged.
        It runs ``chunk`` env-steps (whole swarms) at a time, whose activations stay in the cache
        where a whole batch's would not, and without the global estimator, which only the CE loss
        reads."""
        if not self.with_ce:
            return obs
        B = obs.active.shape[0]
        with torch.no_grad():
            h = torch.cat([self._aggregate(part, self.encode_observation(part))
                           for part in (obs.rows(torch.arange(s, min(s + chunk, B))) for s in range(0, B, chunk))])
        return replace(obs, derived={**(obs.derived or {}), "h": h})

    def _attend(self, obs: Observation, mem: torch.Tensor) -> torch.Tensor:
        """Eqs. (8)-(10) over the tokens ``[m'_i0 || Φ_0], [m_ij || Φ_dj]`` without building them.

        Every projection is linear in the token, so ``W [m || Φ] = W_m m + W_Φ Φ``, and the distance
        encoder is one linear layer, so ``W_Φ Φ(d) = d s + c`` with ``s = W_Φ W_d``, ``c = W_Φ b_d``.
        Then per head the score is ``q·(W_m m) + d (q·s_k)`` plus a term equal for every token
        (which the softmax cancels), and the output is ``Σ_t a_t W_m m_t + (Σ_t a_t d_t) s_v + c_v``
        (weights sum to one). Neighbour messages are projected once per sender (``project_received``)."""
        B, A, M = mem.shape
        K, N = self.n_max - 1, B * A
        de, att = self.distance_encoder, self.attention
        H, dh = att.heads, att.head_dim

        def split(layer):
            w_m, w_phi = layer.weight[:, :M], layer.weight[:, M:]
            return w_m, (w_phi @ de.weight).squeeze(-1), w_phi @ de.bias + layer.bias  # W_m, s, c

        (qm, _, qc), (km, ks, _), (vm, vs, vc) = split(att.w_q), split(att.w_k), split(att.w_v)
        if whole_swarms(obs):
            return self._attend_swarms(obs, mem, qm, qc, km, ks, vm, vs, vc)
        q = (nn.functional.linear(mem, qm) + qc).view(N, 1, H, dh)  # own token, d = 0
        k = torch.cat([nn.functional.linear(mem, km).unsqueeze(2), self.project_received(obs, km)], dim=2)
        v = torch.cat([nn.functional.linear(mem, vm).unsqueeze(2), self.project_received(obs, vm)], dim=2)
        d = torch.cat([torch.zeros_like(obs.distance[..., :1]), obs.distance], dim=-1).view(N, 1 + K, 1)
        scores = (q * k.view(N, 1 + K, H, dh)).sum(-1) + d * (q.view(N, H, dh) * ks.view(H, dh)).sum(-1).unsqueeze(1)
        mask = self.token_mask(obs).view(N, 1 + K, 1)
        weights = torch.softmax((scores / dh ** 0.5).masked_fill(~mask, float("-inf")), dim=1)  # (N, 1+K, H)
        out = (weights.unsqueeze(-1) * v.view(N, 1 + K, H, dh)).sum(1)  # (N, H, dh)
        out = out + (weights * d).sum(1).unsqueeze(-1) * vs.view(H, dh) + vc.view(H, dh)
        return att.w_o(out.reshape(N, H * dh))

    def _attend_swarms(self, obs, mem, qm, qc, km, ks, vm, vs, vc) -> torch.Tensor:
        """``_attend`` for a batch of whole swarms (training): the same numbers, computed as each
        agent's own token plus a masked attention over every agent slot of its swarm
        (``swarm_pairs``), with batched matmuls over ``(B, heads, A, A)`` instead of a gather of
        every receiver's ``K`` neighbour keys and values."""
        B, A, M = mem.shape
        H, dh = self.attention.heads, self.attention.head_dim
        sees, dist = self.swarm_pairs(obs)
        heads = lambda x: x.view(B, A, H, dh).transpose(1, 2)  # noqa: E731  (B, H, A, dh)
        q = heads(nn.functional.linear(mem, qm) + qc)
        sent = obs.own_message[..., :M]  # what every sender sent: the neighbour tokens' messages
        own_score = (q * heads(nn.functional.linear(mem, km))).sum(-1, keepdim=True)  # (B, H, A, 1), d = 0
        dist = dist.unsqueeze(1)  # (B, 1, A, A)
        scores = q @ heads(nn.functional.linear(sent, km)).transpose(-1, -2) + dist * (q @ ks.view(H, dh, 1))
        scores = scores.masked_fill(~sees.unsqueeze(1), float("-inf"))
        weights = torch.softmax(torch.cat([own_score, scores], dim=-1) / dh ** 0.5, dim=-1)  # (B, H, A, 1 + A)
        own_w, nbr_w = weights[..., :1], weights[..., 1:]
        out = own_w * heads(nn.functional.linear(mem, vm)) + nbr_w @ heads(nn.functional.linear(sent, vm))
        out = out + (nbr_w * dist).sum(-1, keepdim=True) * vs.view(H, 1, dh) + vc.view(H, 1, dh)
        return self.attention.w_o(out.transpose(1, 2).reshape(B * A, H * dh))

    def auxiliary_loss(self, global_estimate, obs):
        return None if global_estimate is None else consensus_loss(global_estimate, obs)

    def auxiliary_parameters(self):
        if not self.with_ce:
            return []
        return [p for m in self.ce_module() for p in m.parameters()]


class ConsMACNoCE(ConsMAC):
    """Ablation: ConsMAC without the global estimator and CE loss (trained end to end by PPO)."""

    with_ce = False
