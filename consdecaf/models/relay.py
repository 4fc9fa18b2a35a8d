"""The relay: what a formation network's messages carry after their learned part, and the rank.

Two hand-computed relays (ours, not the paper's; docs/training.md): ``RankRelay`` (``relay_rank``,
``relay_consensus``) relays a rank and swarm-size consensus in two channels, ``MapRelay``
(``relay_map``, ``relay_map``) floods a map of every drone's last known position by id and reads
rank and size off it. Both order drones by ``x + 0.3 y`` (``RANK_KEY_Y``), as ``local_rank``
does from a drone's own observation alone. A relay has no weights: ``relay(obs, agent_index)`` is
``(rank (B, A), size (B, A), channels (B, A, relay.channels))``, the channels being what the drone
sends next. ``FormationModel`` holds one as ``model.relay`` (None without).
"""

from __future__ import annotations

import torch
from torch import nn

from consdecaf.observation import Observation

RANK_KEY_Y = 0.3  # sort key x + 0.3 y: separates every slot of the shapes, ties included (hexagon)


def local_rank(obs: Observation) -> torch.Tensor:
    """``(B, A)`` long: how many visible neighbours lie before the agent in the order x + 0.3 y.

    Computed from the agent's own observation only (neighbour offsets), so it is available in
    flight; it equals the swarm-wide rank whenever the agent sees the whole swarm. Agents of one
    swarm that agree on ranks can agree on slots (slot k = k-th formation point in that order)."""
    rel = obs.neighbours[..., 0] + RANK_KEY_Y * obs.neighbours[..., 1]  # neighbour key - own key
    return ((rel < 0) & obs.visible).sum(-1)


RELAY_CHANNELS = 2  # relayed numbers at the end of a message: rank estimate, swarm-size estimate


def relay_consensus(obs: Observation, offset: int, n_max: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(rank (B, A), size (B, A))`` long: a rank and swarm-size consensus over the message link.

    Each drone relays its estimates (message channels ``offset`` and ``offset + 1``; silence reads
    as 0) and updates them from what its visible neighbours sent one step earlier, in the order
    x + 0.3 y of ``local_rank``:

        rank_i = max over visible predecessors j of (rank_j + 1 + #visible drones between j and i), else 0
        size_i = max(rank_i + 1, max over visible successors j of size_j)

    Information flows one hop per step along the order, so there are no loops and stale values
    wash out within one pass over the swarm. Every rank estimate is then at most the swarm-wide
    rank, and equals it once each drone sees its predecessor in that order — true of every formed
    shape here even at delta_obs 2 m, where ``local_rank`` is swarm-consistent in at most 18 % of
    formed states (docs/training.md)."""
    rel = obs.neighbours[..., 0] + RANK_KEY_Y * obs.neighbours[..., 1]  # (B, A, K), neighbour key - own key
    pred, succ = (rel < 0) & obs.visible, (rel > 0) & obs.visible
    if obs.messages is None or obs.messages.shape[-1] < offset + RELAY_CHANNELS:
        got_rank = got_size = torch.zeros_like(rel)
    else:
        got_rank, got_size = obs.messages[..., offset].round(), obs.messages[..., offset + 1].round()
    # between[b, a, j]: visible predecessors k of the agent that come after j
    between = (pred.unsqueeze(-2) & (rel.unsqueeze(-2) > rel.unsqueeze(-1))).sum(-1)
    cand = torch.where(pred, got_rank + 1 + between, torch.full_like(rel, -1.0))
    rank = cand.max(-1).values.clamp(0, n_max - 1)
    heard = torch.where(succ, got_size, torch.zeros_like(rel)).max(-1).values
    size = torch.maximum(rank + 1, heard).clamp(1, n_max)
    return rank.long(), size.long()


def map_channels(n_max: int) -> int:
    """Message channels of the ``relay_map``: ``(x, y, freshness)`` for each of ``n_max`` ids."""
    return 3 * n_max


def relay_map(obs: Observation, offset: int, n_max: int, agent_index: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(rank (B, A), size (B, A), map (B, A, n_max, 3))``: a swarm map flooded over the link.

    Every message carries, from channel ``offset`` on, a row ``(x, y, freshness)`` per drone id:
    that drone's last known position relative to the destination and how fresh it is (``n_max``
    when it wrote it itself, one less per hop; 0 = unknown, which is also what silence reads as).
    Each step a drone keeps, per id, the freshest row among its own previous map and what its
    visible neighbours sent, ages it by one, and writes its own row (id ``agent_index``) anew.
    A row travels one hop per step and is forgotten after ``n_max`` steps without a refresh, which
    outlasts any path through ``n_max`` drones, so a dropped drone vanishes from every map within
    ``n_max`` steps and nothing circulates for ever (every copy is older than its source).

    Rank and size are read off the map: ``size`` = known drones, ``rank`` = known drones before this
    one in the order x + 0.3 y of ``local_rank`` (ties by id). Unlike ``relay_consensus`` this only
    needs the link graph to be connected, not each drone to see its predecessor; the positions it
    orders are up to one step old per hop."""
    B, A = obs.active.shape
    K, C = obs.visible.shape[-1], map_channels(n_max)
    dtype = obs.own.dtype
    if obs.messages is None or obs.messages.shape[-1] < offset + C:
        own, nbr = obs.own.new_zeros(B, A, n_max, 3), obs.own.new_zeros(B, A, K, n_max, 3)
    else:
        own = (obs.own_message[..., offset:offset + C] if obs.own_message is not None
               else obs.own.new_zeros(B, A, C)).view(B, A, n_max, 3)
        nbr = obs.messages[..., offset:offset + C].view(B, A, K, n_max, 3)
    visible = obs.visible.view(B, A, K, 1)
    own_f = own[..., 2].round()
    nbr_f = torch.where(visible, nbr[..., 2].round(), torch.zeros_like(nbr[..., 2]))
    newest = torch.maximum(own_f, nbr_f.amax(2))  # (B, A, n_max): the freshest copy of each id
    # copies of one id with equal freshness come from the same write, so they are equal: average
    # them rather than pick one (an argmax over the neighbour axis costs ~15x more)
    own_pick = (own_f == newest).to(dtype)
    nbr_pick = ((nbr_f == newest.unsqueeze(2)) & visible).to(dtype)
    xy = own[..., :2] * own_pick.unsqueeze(-1) + (nbr[..., :2] * nbr_pick.unsqueeze(-1)).sum(2)
    xy = xy / (own_pick + nbr_pick.sum(2)).clamp(min=1.0).unsqueeze(-1) * (newest > 0).unsqueeze(-1).to(dtype)
    table = torch.cat([xy, (newest - 1).clamp(min=0).unsqueeze(-1)], dim=-1)  # one step older
    mine = nn.functional.one_hot(agent_index.long().clamp(0, n_max - 1), n_max).bool()  # (B, A, n_max)
    own_row = torch.cat([obs.own[..., :2], torch.full_like(obs.own[..., :1], float(n_max))], dim=-1)
    table = torch.where(mine.unsqueeze(-1), own_row.unsqueeze(2), table)
    table = table * obs.active.view(B, A, 1, 1).to(dtype)
    known = table[..., 2] > 0
    key = table[..., 0] + RANK_KEY_Y * table[..., 1]
    own_key = obs.own[..., 0] + RANK_KEY_Y * obs.own[..., 1]
    ids = torch.arange(n_max, device=key.device)
    before = (key < own_key.unsqueeze(-1)) | ((key == own_key.unsqueeze(-1)) & (ids < agent_index.unsqueeze(-1)))
    rank = (known & before & ~mine).sum(-1).clamp(0, n_max - 1)
    size = known.sum(-1).clamp(1, n_max)
    return rank, size, table


class RankRelay:
    """``relay_rank``: a rank and swarm-size consensus in ``RELAY_CHANNELS`` message channels from
    ``offset`` on (``relay_consensus``)."""

    def __init__(self, n_max: int, offset: int):
        self.n_max, self.offset, self.channels = n_max, offset, RELAY_CHANNELS

    def __call__(self, obs: Observation, agent_index: torch.Tensor | None = None):
        rank, size = relay_consensus(obs, self.offset, self.n_max)
        return rank, size, torch.stack([rank, size], dim=-1).to(obs.own.dtype)


class MapRelay:
    """``relay_map``: the flooded swarm map in ``map_channels(n_max)`` message channels from
    ``offset`` on (``relay_map``); a drone's id is ``agent_index``, its slot when not given."""

    def __init__(self, n_max: int, offset: int):
        self.n_max, self.offset, self.channels = n_max, offset, map_channels(n_max)

    def __call__(self, obs: Observation, agent_index: torch.Tensor | None = None):
        if agent_index is None:
            B, A = obs.active.shape
            agent_index = torch.arange(A, device=obs.own.device).expand(B, A)
        rank, size, table = relay_map(obs, self.offset, self.n_max, agent_index)
        return rank, size, table.flatten(-2)
