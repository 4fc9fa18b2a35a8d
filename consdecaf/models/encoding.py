"""Observation encoding: the first part of the network input ``o_i``, read off the observation.

``ObservationEncoding(obs, agent_index, rank)`` is ``(B, A, size)``: the own state and the visible
neighbours (padding rows forced to zero, so what is not visible cannot leak in), scaled by fixed
constants that keep tanh layers out of saturation; then, when configured, the one-hot agent slot
index (``agent_id``) and the one-hot of a rank (``rank_feature``, or the fallback of a relay or
slot hint without messages, ``FormationModel.local_rank_input``). ``FormationModel`` appends the
relay's one-hots (``relay``) and the hint (``hints``) after it.
"""

from __future__ import annotations

import torch
from torch import nn

from consdecaf.observation import Observation, observation_size

# Fixed input scaling so tanh layers are not saturated: positions relative to the destination
# start ~10 m away, neighbour offsets are within delta_obs, speeds within a few m/s.
OWN_SCALE = (0.2, 0.2, 0.5, 0.5)
NEIGHBOUR_SCALE = (0.5, 0.5, 0.5, 0.5, 0.5, 1.0)


class ObservationEncoding(nn.Module):
    """The scaled observation plus the agent-id and rank one-hots; no weights (see the module)."""

    def __init__(self, n_max: int, agent_id: bool = False, rank: bool = False):
        super().__init__()
        self.n_max, self.agent_id, self.rank = n_max, bool(agent_id), bool(rank)
        self.size = observation_size(n_max) + (n_max if self.agent_id else 0) + (n_max if self.rank else 0)
        self.register_buffer("own_scale", torch.tensor(OWN_SCALE), persistent=False)
        self.register_buffer("neighbour_scale", torch.tensor(NEIGHBOUR_SCALE), persistent=False)

    def forward(self, obs: Observation, agent_index: torch.Tensor | None = None,
                rank: torch.Tensor | None = None, rank_on: bool = True) -> torch.Tensor:
        """``agent_index (B, A)`` overrides the slot index (a single drone in flight passes its
        own); ``rank (B, A)`` is the rank to one-hot (with ``rank``), read as zero when not
        ``rank_on`` (the ``rank`` ablation)."""
        act = obs.active.unsqueeze(-1).to(obs.own.dtype)
        own = obs.own * self.own_scale * act
        nbr = obs.neighbours * self.neighbour_scale * obs.visible.unsqueeze(-1).to(obs.own.dtype)
        parts = [own, nbr.flatten(-2) * act]
        if self.agent_id:
            B, A = obs.active.shape
            if agent_index is None:
                agent_index = torch.arange(A, device=own.device).expand(B, A)
            parts.append(nn.functional.one_hot(agent_index.long(), self.n_max).to(own.dtype) * act)
        if self.rank:
            on = act * (1.0 if rank_on else 0.0)
            parts.append(nn.functional.one_hot(rank, self.n_max).to(own.dtype) * on)
        return torch.cat(parts, dim=-1)
