"""Building blocks every formation network shares: config, init, input encoding, masked attention.

Every model maps one ``consdecaf.observation.Observation`` of ``(batch, agents)`` local states to
``(action_mean (B, A, 2), next_message (B, A, M) or None, h (B, A, H) or None,
global_estimate (B, A, n_max*4) or None)`` in ONE batched forward — no loop over agents — which is
also exactly what a single drone in flight runs with ``B = A = 1``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
from torch import nn

from consdecaf.observation import Observation, observation_size

HIDDEN_GAIN = math.sqrt(2.0)
POLICY_GAIN = 0.01
VALUE_GAIN = 1.0


@dataclass
class ModelConfig:
    """Network sizes and options; defaults are the paper's Table I."""

    hidden: int = 256  #: width of every hidden MLP layer (paper: 256)
    message_size: int = 256  #: message and aggregated-vector size M (paper: 256)
    distance_code: int = 32  #: distance-encoder output size (eq. 8, Φ_d)
    heads: int = 4  #: attention heads (paper: 4)
    agent_id: bool = False  #: append a one-hot agent slot index to o_i (symmetry breaker, see docs/training.md)
    rank_feature: bool = False  #: append a one-hot of the own rank by x + 0.3 y among the visible neighbours (a local symmetry breaker)
    relay_rank: bool = False  #: messages also carry a rank and swarm-size consensus (``relay_consensus``); o_i gets their one-hots. Models without messages use the local rank instead
    relay_map: bool = False  #: messages carry a map instead: every drone's last known position by id, flooded hop by hop (``relay_map``); rank and size are read off it. Needs each drone's id (its slot; ``agent_index`` in flight)
    slot_hint: bool = False  #: append the offset from the own slot at the destination (slot = rank-th formation point of the estimated size, ``slot_offsets``); a deviation from the paper, see docs/training.md
    match_hint: bool = False  #: like ``slot_hint``, but the own point is the drone's partner in the min-sum matching of itself and its visible neighbours to the formation's points at the destination (``matched_point``), computed by each drone from its own view, for the swarm size it estimates (``_swarm_size``: with ``relay_map`` the ids on its map; ``relay_rank``'s relayed size overcounts a moving swarm); a deviation from the paper, see docs/training.md
    match_frame: str = "destination"  #: where ``match_hint`` places the formation: "destination" (at the destination) or "centroid" (at the centroid of the drones the drone knows of: itself and its visible neighbours, the frame the Hausdorff metric is measured in)
    slot_spacing: float = 1.0  #: formation spacing the slot or match hint assumes (must equal the env's spacing)

    def __post_init__(self):
        if self.match_frame not in ("destination", "centroid"):
            raise ValueError(f"match_frame must be 'destination' or 'centroid', got {self.match_frame!r}")
        if self.slot_hint and self.match_hint:
            raise ValueError("slot_hint and match_hint are two ways to point a drone at its own formation "
                             "point; choose one")


def layer_init(layer: nn.Linear, gain: float) -> nn.Linear:
    """Orthogonal weights with an explicit gain, zero bias — the ONE init helper (CleanRL style).
    Gains: ``HIDDEN_GAIN`` (sqrt 2) for hidden layers, ``POLICY_GAIN`` (0.01) for the action
    head, ``VALUE_GAIN`` (1.0) for the value head."""
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(inputs: int, hidden: int, outputs: int, layers: int = 2, out_gain: float = HIDDEN_GAIN) -> nn.Sequential:
    """``layers`` tanh hidden layers of width ``hidden`` then a linear output (paper: MLPs of 2 layers)."""
    mods: list[nn.Module] = []
    size = inputs
    for _ in range(layers):
        mods += [layer_init(nn.Linear(size, hidden), HIDDEN_GAIN), nn.Tanh()]
        size = hidden
    mods.append(layer_init(nn.Linear(size, outputs), out_gain))
    return nn.Sequential(*mods)


# Fixed input scaling so tanh layers are not saturated: positions relative to the destination
# start ~10 m away, neighbour offsets are within delta_obs, speeds within a few m/s.
_OWN_SCALE = (0.2, 0.2, 0.5, 0.5)
_NEIGHBOUR_SCALE = (0.5, 0.5, 0.5, 0.5, 0.5, 1.0)


class FormationModel(nn.Module):
    """Base class: observation encoding shared by all models. Subclasses implement ``forward``."""

    uses_messages = True
    relay_only = False  #: messages are only the relayed consensus (no learned part)

    def __init__(self, n_max: int, config: ModelConfig | None = None):
        super().__init__()
        self.n_max, self.config = n_max, config or ModelConfig()
        relayed = bool(self.config.relay_rank) or bool(self.config.relay_map)
        self.relay = self.uses_messages and (relayed or self.relay_only)
        self.relay_kind = "map" if self.config.relay_map else "rank"
        #: size of the learned part of a message; ``message_size`` is what is sent (learned part,
        #: then the relayed numbers when ``relay``: ``RELAY_CHANNELS`` or the map's ``3 n_max``)
        self.learned_size = self.config.message_size if self.uses_messages and not self.relay_only else 0
        self.relay_size = (map_channels(n_max) if self.relay_kind == "map" else RELAY_CHANNELS) if self.relay else 0
        self.message_size = self.learned_size + self.relay_size
        #: the local-rank one-hot is an input: asked for, or the fallback of a relay or slot hint without messages
        self.local_rank_input = bool(self.config.rank_feature) or (
            (relayed or bool(self.config.slot_hint)) and not self.relay)
        self.obs_size = (observation_size(n_max) + (n_max if self.config.agent_id else 0)
                         + (n_max if self.local_rank_input else 0) + (2 * n_max if self.relay else 0)
                         + (SLOT_HINT_FEATURES if self.config.slot_hint or self.config.match_hint else 0))
        if self.config.slot_hint:
            self.register_buffer("slot_table", slot_offsets(n_max, self.config.slot_spacing), persistent=False)
        if self.config.match_hint:
            from consdecaf.formations import formation_table

            targets, valid = formation_table(n_max, self.config.slot_spacing)
            self.register_buffer("match_targets", targets, persistent=False)
            self.register_buffer("match_valid", valid, persistent=False)
        self.register_buffer("own_scale", torch.tensor(_OWN_SCALE), persistent=False)
        #: inputs switched off at inference, for ablations (``consdecaf.ablation``): "hint" (the slot or
        #: match hint reads zero), "relay" (relayed rank and size replaced by the drone's local
        #: estimates: rank among and count of what it sees), "rank" (the local-rank one-hot reads zero)
        self.ablations: frozenset[str] = frozenset()
        self.register_buffer("neighbour_scale", torch.tensor(_NEIGHBOUR_SCALE), persistent=False)

    def precompute(self, obs: Observation) -> Observation:
        """``obs`` with ``derived`` filled: everything the forward computes from the observation
        alone — the encoded ``o_i`` and, with a relay, the rank, size and channels to send — so that
        a PPO update, which runs the same batch through the network ``epochs x minibatches`` times,
        computes it once (``Observation.rows`` slices it with the minibatch). The forward's outputs
        are the same with or without it; ``agent_index`` is the slot, as in training.

        A batch of whole swarms (``whole_swarms``) also drops ``messages``, the copies each agent
        received: the models read them off their senders' ``own_message`` rows, and what else
        needs them (the relay) is in ``derived``, so a minibatch need not slice them."""
        with torch.no_grad():
            derived = dict(obs.derived or {})  # what is there already (a rollout's) is kept
            if self.relay:
                rank, size, channels = self._relayed(obs)
                self._relay_cache = None
                derived.update(rank=rank, size=size, channels=channels)
            derived["features"] = self.encode_observation(replace(obs, derived=derived or None))
            if whole_swarms(obs):
                if self.learned_size:
                    derived["sees"], derived["pair_distance"] = self.swarm_pairs(obs)
                return replace(obs, derived=derived, messages=None)
        return replace(obs, derived=derived)

    def encode_observation(self, obs: Observation, agent_index: torch.Tensor | None = None) -> torch.Tensor:
        """``o_i (B, A, obs_size)``: own state and visible neighbours (padding rows forced to zero so
        what is not visible cannot leak in), scaled; plus the one-hot slot index when configured.
        ``agent_index (B, A)`` overrides the slot index (a single drone in flight passes its own)."""
        if agent_index is None and obs.derived is not None and "features" in obs.derived:
            return obs.derived["features"]
        act = obs.active.unsqueeze(-1).to(obs.own.dtype)
        own = obs.own * self.own_scale * act
        nbr = obs.neighbours * self.neighbour_scale * obs.visible.unsqueeze(-1).to(obs.own.dtype)
        parts = [own, nbr.flatten(-2) * act]
        if self.config.agent_id:
            B, A = obs.active.shape
            if agent_index is None:
                agent_index = torch.arange(A, device=own.device).expand(B, A)
            parts.append(nn.functional.one_hot(agent_index.long(), self.n_max).to(own.dtype) * act)
        if self.local_rank_input:
            rank = local_rank(obs)
            on = act * (0.0 if "rank" in self.ablations else 1.0)
            parts.append(nn.functional.one_hot(rank, self.n_max).to(own.dtype) * on)
        if self.relay:
            rank, size, _ = self._relayed(obs, agent_index)
            parts += [nn.functional.one_hot(rank, self.n_max).to(own.dtype) * act,
                      nn.functional.one_hot(size - 1, self.n_max).to(own.dtype) * act]
        if self.config.slot_hint or self.config.match_hint:
            if self.config.slot_hint:  # the rank above: relayed, or the local one without messages
                point = self.slot_table[self._swarm_size(obs, agent_index), rank]
            else:
                point = obs.own_point if obs.own_point is not None else self.own_point(obs, agent_index)
            error = obs.own[..., :2] - point  # own position - own point at the destination
            if "hint" in self.ablations:
                error = torch.zeros_like(error)
            parts += [error * 0.2 * act, error.clamp(-1.0, 1.0) * act]
        return torch.cat(parts, dim=-1)

    def _swarm_size(self, obs: Observation, agent_index: torch.Tensor | None = None) -> torch.Tensor:
        """``(B, A)`` the swarm size a drone estimates: relayed with the relay, else itself plus its
        visible neighbours."""
        if self.relay:
            return self._relayed(obs, agent_index)[1]
        return (obs.visible.sum(-1) + 1).clamp(max=self.n_max)

    def own_point(self, obs: Observation, agent_index: torch.Tensor | None = None) -> torch.Tensor:
        """``match_hint``: each drone's own formation point ``(B, A, 2)`` relative to the destination
        (``matched_point``) for the swarm size it estimates."""
        size = self._swarm_size(obs, agent_index)
        return matched_point(obs, self.match_targets[size], self.match_valid[size],
                             centroid=self.config.match_frame == "centroid")

    def _relayed(self, obs: Observation, agent_index: torch.Tensor | None = None):
        """``(rank, size, relayed channels to send)`` of ``obs`` (``relay_consensus`` or
        ``relay_map``), computed once per forward: ``encode_observation`` needs rank and size for
        the one-hots and ``finish`` the channels to send. The cache is matched by the identity of
        ``obs`` and dropped by ``finish``, so it never outlives one forward."""
        if agent_index is None and obs.derived is not None and "channels" in obs.derived:
            return obs.derived["rank"], obs.derived["size"], obs.derived["channels"]
        cached = getattr(self, "_relay_cache", None)
        if cached is not None and cached[0] is obs:
            return cached[1]
        if self.relay_kind == "map":
            if agent_index is None:
                B, A = obs.active.shape
                agent_index = torch.arange(A, device=obs.own.device).expand(B, A)
            rank, size, table = relay_map(obs, self.learned_size, self.n_max, agent_index)
            result = rank, size, table.flatten(-2)
        else:
            rank, size = relay_consensus(obs, self.learned_size, self.n_max)
            result = rank, size, torch.stack([rank, size], dim=-1).to(obs.own.dtype)
        if "relay" in self.ablations:  # what the drone knows without the relay; it still sends its own
            result = local_rank(obs), (obs.visible.sum(-1) + 1).clamp(max=self.n_max), result[2]
        self._relay_cache = (obs, result)
        return result

    def received_messages(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor]:
        """``(own_message (B, A, M), neighbour messages (B, A, K, M))``, invisible rows zeroed."""
        B, A = obs.active.shape
        K, M = self.n_max - 1, self.learned_size
        # None: the first step, or a caller that sends none: silence
        own = obs.own_message[..., :M] if obs.own_message is not None else obs.own.new_zeros(B, A, M)
        own = own * obs.active.unsqueeze(-1).to(obs.own.dtype)
        if obs.messages is None:
            return own, obs.own.new_zeros(B, A, K, M)
        return own, obs.messages[..., :M] * obs.visible.unsqueeze(-1).to(obs.messages.dtype)

    def project_received(self, obs: Observation, weight: torch.Tensor) -> torch.Tensor:
        """``F.linear(received neighbour messages, weight)`` ``(B, A, K, out)``.

        When the batch holds whole swarms (training), every sender's message is projected once and
        gathered for its receivers — the same numbers as projecting each received copy, K times
        cheaper. A single drone (flight) projects the copies it received."""
        B, A = obs.active.shape
        if whole_swarms(obs):
            # no visibility multiply: the attention mask gives invisible keys exactly zero weight
            sent = nn.functional.linear(obs.own_message[..., :self.learned_size], weight)
            batch = torch.arange(B, device=sent.device).view(B, 1, 1)
            return sent[batch, obs.neighbour_index.clamp(min=0)]
        if obs.messages is None:
            return obs.own.new_zeros(B, A, self.n_max - 1, weight.shape[0])
        return nn.functional.linear(self.received_messages(obs)[1], weight)

    def swarm_pairs(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor]:
        """``(sees (B, A, A) bool, distance (B, A, A))`` over agent slots: ``sees[b, i, j]`` when
        ``i`` sees neighbour ``j`` (never itself), at ``distance[b, i, j]`` (0 where not seen). The
        neighbour lists of ``obs`` laid out by sender slot, for attention over whole swarms
        (``whole_swarms``); from ``derived`` when precomputed."""
        if obs.derived is not None and "sees" in obs.derived:
            return obs.derived["sees"], obs.derived["pair_distance"]
        B, A = obs.active.shape
        index = torch.where(obs.visible, obs.neighbour_index, A)  # padding rows go to a spare column
        sees = obs.visible.new_zeros(B, A, A + 1).scatter_(2, index, obs.visible)[..., :A]
        distance = obs.distance.new_zeros(B, A, A + 1).scatter_(2, index, obs.distance)[..., :A]
        return sees, distance

    def token_mask(self, obs: Observation) -> torch.Tensor:
        """``(B, A, 1 + K)`` keys the attention may look at: the agent itself and visible neighbours."""
        own = torch.ones_like(obs.visible[..., :1])
        return torch.cat([own, obs.visible], dim=-1)

    def finish(self, obs: Observation, action_mean, next_message, *outputs):
        """Zero every per-agent output in inactive slots (paper: inactive drones are all-zero), and
        append the relayed rank and swarm size to the message when ``relay``."""
        if self.relay and next_message is not None:
            relayed = self._relayed(obs)[2]
            self._relay_cache = None  # the forward is over
            next_message = torch.cat([next_message, relayed.to(next_message.dtype)], dim=-1)
        act = obs.active.unsqueeze(-1)
        return tuple(None if o is None else o * act.to(o.dtype) for o in (action_mean, next_message, *outputs))

    def auxiliary_loss(self, global_estimate: torch.Tensor | None, obs: Observation) -> torch.Tensor | None:
        """The model's own supervised loss (CE, reconstruction), or None."""
        return None

    def auxiliary_parameters(self) -> list[nn.Parameter]:
        """Parameters trained only by ``auxiliary_loss``; the PPO loss must not reach them."""
        return []

    def freeze_auxiliary(self, obs: Observation) -> Observation:
        """``obs`` with what the parameters trained only by ``auxiliary_loss`` compute, done once,
        so later forwards on it skip them and give no auxiliary loss (``TrainConfig.ce_epochs``).
        Only where the policy sees that output detached are the numbers unchanged; other models
        return ``obs`` as it is."""
        return obs


class MaskedAttention(nn.Module):
    """Multi-head attention (eq. 10) of the agent's own token over its ``1 + K`` tokens.

    Only the own token's query is computed: that row is the agent's aggregated vector ``h``.
    ``attend`` works on projected ``q (N, inner)``, ``k, v (N, T, inner)`` and ``mask (N, T)``
    (token 0 is the agent itself, always valid; masked keys get ``-inf``). With at most 8 tokens,
    broadcast multiply-and-sum beats tiny batched matmuls and needs no transposes. Models project
    the tokens themselves (``w_q``, ``w_k``, ``w_v`` hold the weights) so that a neighbour's
    message is projected once per sender, not once per receiver (``FormationModel.project_received``).
    """

    def __init__(self, dim: int, out: int, heads: int, query_dim: int | None = None):
        super().__init__()
        self.heads = heads
        self.head_dim = max(1, out // heads)
        self.inner = inner = self.head_dim * heads
        self.w_q = layer_init(nn.Linear(query_dim or dim, inner), 1.0)
        self.w_k = layer_init(nn.Linear(dim, inner), 1.0)
        self.w_v = layer_init(nn.Linear(dim, inner), 1.0)
        self.w_o = layer_init(nn.Linear(inner, out), 1.0)

    def attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        N, T, _ = k.shape
        H, dh = self.heads, self.head_dim
        k, v = k.view(N, T, H, dh), v.view(N, T, H, dh)
        scores = (q.view(N, 1, H, dh) * k).sum(-1) / math.sqrt(dh)  # (N, T, H); ε = head size
        scores = scores.masked_fill(~mask.view(N, T, 1), float("-inf"))
        weights = torch.softmax(scores, dim=1).unsqueeze(-1)  # (N, T, H, 1)
        return self.w_o((weights * v).sum(1).reshape(N, H * dh))

    def forward(self, query: torch.Tensor, tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Plain form: ``query (N, Dq)``, ``tokens (N, T, D)``."""
        return self.attend(self.w_q(query), self.w_k(tokens), self.w_v(tokens), mask)


RANK_KEY_Y = 0.3  # sort key x + 0.3 y: separates every slot of the shapes, ties included (hexagon)


def local_rank(obs: Observation) -> torch.Tensor:
    """``(B, A)`` long: how many visible neighbours lie before the agent in the order x + 0.3 y.

    Computed from the agent's own observation only (neighbour offsets), so it is available in
    flight; it equals the swarm-wide rank whenever the agent sees the whole swarm. Agents of one
    swarm that agree on ranks can agree on slots (slot k = k-th formation point in that order)."""
    rel = obs.neighbours[..., 0] + RANK_KEY_Y * obs.neighbours[..., 1]  # neighbour key - own key
    return ((rel < 0) & obs.visible).sum(-1)


SLOT_HINT_FEATURES = 4  # slot error scaled by 0.2 (coarse, the whole range) and clipped to 1 m (fine)


def slot_offsets(n_max: int, spacing: float = 1.0) -> torch.Tensor:
    """``(n_max + 1, n_max, 2)``: for a swarm of ``n`` drones, its formation's points (centroid at
    the origin) in the order x + 0.3 y of ``local_rank``, so the drone of rank ``k`` owns row
    ``[n, k]``; rows past ``n`` repeat the last point (a rank estimate can never exceed ``n - 1``,
    see ``relay_consensus``, but the local fallback of a drone that sees more than it should can)."""
    from consdecaf.formations import formation_table

    targets, valid = formation_table(n_max, spacing)
    table = torch.zeros(n_max + 1, n_max, 2)  # a lone drone (n = 1) owns the origin
    for n in range(2, n_max + 1):
        points = targets[n][valid[n]]
        points = points[torch.argsort(points[:, 0] + RANK_KEY_Y * points[:, 1])]
        table[n, :n] = points
        table[n, n:] = points[-1]
    return table


def matched_point(obs: Observation, points: torch.Tensor, valid: torch.Tensor, centroid: bool = False) -> torch.Tensor:
    """``(B, A, 2)``: each drone's own formation point (relative to the destination) under the
    min-sum matching of the drones it knows of — itself and its visible neighbours, placed by its
    own observation — to ``points (B, A, P, 2)`` (the formation centred at the origin, ``valid
    (B, A, P)`` marking its points), placed at the destination or, with ``centroid``, at the
    centroid of the drones it knows of; solved by every drone for itself
    (``consdecaf.metrics.min_sum_assignment``).

    Drones that see one another solve the same problem, so they pick distinct points without
    exchanging a word; and the matching is stable while drones fly straight at their points (each
    such move shortens the chosen matching by its length and any other by at most that). A drone
    left without a point (it sees more drones than the formation has points) takes its nearest."""
    from consdecaf.metrics import _pairwise, min_sum_assignment

    own = obs.own[..., :2]
    drones = torch.cat([own.unsqueeze(-2), own.unsqueeze(-2) + obs.neighbours[..., :2]], dim=-2)
    known = torch.cat([torch.ones_like(obs.visible[..., :1]), obs.visible], dim=-1)
    if centroid:
        weight = known.unsqueeze(-1).to(drones.dtype)
        points = points + ((drones * weight).sum(-2) / weight.sum(-2)).unsqueeze(-2)
    cost = _pairwise(drones, points)  # (B, A, 1 + K, P)
    mine = min_sum_assignment(cost, known, valid)[..., 0]
    nearest = cost[..., 0, :].masked_fill(~valid, float("inf")).argmin(-1)
    pick = torch.where(mine >= 0, mine, nearest)
    return torch.gather(points, -2, pick[..., None, None].expand(*pick.shape, 1, 2)).squeeze(-2)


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


def whole_swarms(obs: Observation) -> bool:
    """Whether ``obs`` holds whole swarms (a training batch), every neighbour's message being its
    sender's ``own_message`` row, rather than one drone and the copies it received (flight)."""
    return (obs.own_message is not None and obs.active.shape[1] > 1
            and int(obs.neighbour_index.max()) < obs.active.shape[1])


def gather_senders(sent: torch.Tensor, neighbour_index: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
    """Rows of ``sent (B, A, F)`` for each agent's neighbours: ``(B, A, K, F)``, zeros where not
    visible — exactly how ``build_observation`` places received messages."""
    B = sent.shape[0]
    batch = torch.arange(B, device=sent.device).view(B, 1, 1)
    return sent[batch, neighbour_index.clamp(min=0)] * visible.unsqueeze(-1).to(sent.dtype)


def consensus_loss(global_estimate: torch.Tensor, obs: Observation) -> torch.Tensor:
    """Eq. (12): pointwise KL(softmax(o_g) || ê), averaged over active agents.

    ``global_estimate (B, A, n_max*4)`` is a log-softmax; ``obs.global_obs (B, n_max, 4)``."""
    target = torch.softmax(obs.global_obs.flatten(1), dim=-1).unsqueeze(1)  # (B, 1, n_max*4)
    kl = (target * (torch.log(target.clamp_min(1e-12)) - global_estimate)).sum(-1)  # (B, A)
    act = obs.active.to(kl.dtype)
    return (kl * act).sum() / act.sum().clamp_min(1.0)


class Critic(nn.Module):
    """Centralized value function V_φ: a 3-layer MLP on ``FormationEnv.global_state()`` (B, 5N+3).

    One value per state ``(B,)`` for the shared reward, or with ``agents`` one per agent slot
    ``(B, agents)`` for per-agent rewards (``EnvConfig.local_reward``)."""

    def __init__(self, state_size: int, hidden: int = 256, agents: int | None = None):
        super().__init__()
        self.agents = agents
        self.net = mlp(state_size, hidden, agents or 1, layers=3, out_gain=VALUE_GAIN)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        out = self.net(state * 0.2)
        return out if self.agents else out.squeeze(-1)
