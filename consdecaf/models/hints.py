"""The hints: each drone's offset from its own formation point, appended to its observation.

Ours, not the paper's (docs/training.md): ``SlotHint`` (``slot_hint``) takes the point of the
formation, for the swarm size the drone estimates, whose rank in the order ``x + 0.3 y`` is the
drone's rank (``slot_offsets``); ``MatchHint`` (``match_hint``) takes its partner in the min-sum
matching of itself and the neighbours it sees to the formation's points (``matched_point``). The
formation is placed at the destination. Either gives ``SLOT_HINT_FEATURES`` inputs: the offset
scaled by 0.2 (coarse, the whole range) and clipped to 1 m (fine). A hint has no weights, only
the formation tables as non-persistent buffers; ``FormationModel`` holds one as ``model.hint``.
"""

from __future__ import annotations

import torch
from torch import nn

from consdecaf.formations import formation_table
from consdecaf.observation import Observation

from .relay import RANK_KEY_Y

SLOT_HINT_FEATURES = 4  # slot error scaled by 0.2 (coarse, the whole range) and clipped to 1 m (fine)


def slot_offsets(n_max: int, spacing: float = 1.0, shape: str = "default") -> torch.Tensor:
    """``(n_max + 1, n_max, 2)``: for a swarm of ``n`` drones, its formation's points (centroid at
    the origin) in the order x + 0.3 y of ``local_rank``, so the drone of rank ``k`` owns row
    ``[n, k]``; rows past ``n`` repeat the last point (a rank estimate can never exceed ``n - 1``,
    see ``relay_consensus``, but the local fallback of a drone that sees more than it should can)."""
    targets, valid = formation_table(n_max, spacing, shape=shape)
    table = torch.zeros(n_max + 1, n_max, 2)  # a lone drone (n = 1) owns the origin
    for n in range(2, n_max + 1):
        points = targets[n][valid[n]]
        points = points[torch.argsort(points[:, 0] + RANK_KEY_Y * points[:, 1])]
        table[n, :n] = points
        table[n, n:] = points[-1]
    return table


def matched_point(obs: Observation, points: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``(B, A, 2)``: each drone's own formation point (relative to the destination) under the
    min-sum matching of the drones it knows of — itself and its visible neighbours, placed by its
    own observation — to ``points (B, A, P, 2)`` (the formation centred at the origin, ``valid
    (B, A, P)`` marking its points), placed at the destination; solved by every drone for itself
    (``consdecaf.metrics.min_sum_assignment``).

    Drones that see one another solve the same problem, so they pick distinct points without
    exchanging a word; and the matching is stable while drones fly straight at their points (each
    such move shortens the chosen matching by its length and any other by at most that). A drone
    left without a point (it sees more drones than the formation has points) takes its nearest."""
    from consdecaf.metrics import _pairwise, min_sum_assignment

    own = obs.own[..., :2]
    drones = torch.cat([own.unsqueeze(-2), own.unsqueeze(-2) + obs.neighbours[..., :2]], dim=-2)
    known = torch.cat([torch.ones_like(obs.visible[..., :1]), obs.visible], dim=-1)
    cost = _pairwise(drones, points)  # (B, A, 1 + K, P)
    mine = min_sum_assignment(cost, known, valid)[..., 0]
    nearest = cost[..., 0, :].masked_fill(~valid, float("inf")).argmin(-1)
    pick = torch.where(mine >= 0, mine, nearest)
    return torch.gather(points, -2, pick[..., None, None].expand(*pick.shape, 1, 2)).squeeze(-2)


class Hint(nn.Module):
    """A drone's own formation point ``point(obs, rank, size) (B, A, 2)``, relative to the
    destination as ``obs.own``, for its rank and the swarm size it estimates; ``features`` turns
    it into the ``SLOT_HINT_FEATURES`` inputs."""

    def point(self, obs: Observation, rank: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    @staticmethod
    def features(obs: Observation, point: torch.Tensor, off: bool = False) -> torch.Tensor:
        """``(B, A, 4)``: own position minus ``point``, scaled by 0.2 and clipped to 1 m; zero with
        ``off`` (the ``hint`` ablation: as for a drone standing on its point) and in inactive slots."""
        act = obs.active.unsqueeze(-1).to(obs.own.dtype)
        error = obs.own[..., :2] - point
        if off:
            error = torch.zeros_like(error)
        return torch.cat([error * 0.2 * act, error.clamp(-1.0, 1.0) * act], dim=-1)


class SlotHint(Hint):
    """``slot_hint``: the rank-th point of the formation of the estimated size (``slot_offsets``)."""

    def __init__(self, n_max: int, spacing: float = 1.0, shape: str = "default"):
        super().__init__()
        self.register_buffer("table", slot_offsets(n_max, spacing, shape), persistent=False)

    def point(self, obs, rank, size):
        return self.table[size, rank]


class MatchHint(Hint):
    """``match_hint``: the drone's partner in the min-sum matching of what it sees to the formation
    of the estimated size (``matched_point``); ``obs.own_point`` when already solved (a rollout
    stores it, so the update does not solve the same matchings again)."""

    def __init__(self, n_max: int, spacing: float = 1.0, shape: str = "default"):
        super().__init__()
        targets, valid = formation_table(n_max, spacing, shape=shape)
        self.register_buffer("targets", targets, persistent=False)
        self.register_buffer("valid", valid, persistent=False)

    def solve(self, obs: Observation, size: torch.Tensor) -> torch.Tensor:
        return matched_point(obs, self.targets[size], self.valid[size])

    def point(self, obs, rank, size):
        return obs.own_point if obs.own_point is not None else self.solve(obs, size)
