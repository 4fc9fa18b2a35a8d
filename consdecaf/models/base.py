"""Building blocks every formation network shares: config, init, the base class, masked attention.

``FormationModel`` is composed of named pieces without weights, each in its own module:
``encoding.ObservationEncoding`` (the scaled observation and its one-hots), ``relay`` (what
messages carry besides the learned part: ``RankRelay``, ``MapRelay``) and ``hints`` (the offset
from the drone's own formation point: ``SlotHint``, ``MatchHint``).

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

from consdecaf.observation import Observation

from .encoding import ObservationEncoding
from .hints import SLOT_HINT_FEATURES, MatchHint, SlotHint
from .relay import MapRelay, RankRelay, local_rank

HIDDEN_GAIN = math.sqrt(2.0)
POLICY_GAIN = 0.01
VALUE_GAIN = 1.0


@dataclass
class ModelConfig:
    """Network sizes and options; defaults are the paper's Table I."""

    hidden: int = 256
    """width of every hidden MLP layer (paper: 256)"""
    message_size: int = 256
    """message and aggregated-vector size M (paper: 256)"""
    distance_code: int = 32
    """distance-encoder output size (eq. 8, Φ_d)"""
    heads: int = 4
    """attention heads (paper: 4)"""
    agent_id: bool = False
    """append a one-hot agent slot index to o_i (symmetry breaker, see docs/training.md)"""
    rank_feature: bool = False
    """append a one-hot of the own rank by x + 0.3 y among the visible neighbours (a local
    symmetry breaker)"""
    relay_rank: bool = False
    """messages also carry a rank and swarm-size consensus (``relay_consensus``); o_i gets their
    one-hots. Models without messages use the local rank instead"""
    relay_map: bool = False
    """messages carry a map instead: every drone's last known position by id, flooded hop by hop
    (``relay_map``); rank and size are read off it. Needs each drone's id (its slot;
    ``agent_index`` in flight)"""
    slot_hint: bool = False
    """append the offset from the own slot at the destination (slot = rank-th formation point of
    the estimated size, ``slot_offsets``); a deviation from the paper, see docs/training.md"""
    match_hint: bool = False
    """like ``slot_hint``, but the own point is the drone's partner in the min-sum matching of
    itself and its visible neighbours to the formation's points at the destination
    (``matched_point``), computed by each drone from its own view, for the swarm size it
    estimates (``_swarm_size``: with ``relay_map`` the ids on its map; ``relay_rank``'s
    relayed size overcounts a moving swarm); a deviation from the paper, see docs/training.md"""
    map_hint: bool = False
    """with ``match_hint`` and ``relay_map``: the matching takes every drone on the drone's flooded
    map (its own row as it sent it), not only what it sees (``consdecaf.controllers.map_point``,
    the classical controller's point); drones whose maps agree then pick distinct points also when
    the formation is wider than ``delta_obs``. A deviation from the paper (docs/training.md)"""
    slot_spacing: float = 1.0
    """formation spacing the slot or match hint assumes (must equal the env's spacing)"""
    slot_shape: str = "default"
    """formation shape the slot or match hint assumes (``consdecaf.formations.SHAPES``; must equal
    the env's shape)"""

    def __post_init__(self):
        if self.slot_hint and self.match_hint:
            raise ValueError("slot_hint and match_hint are two ways to point a drone at its own formation "
                             "point; choose one")
        if self.map_hint and not (self.match_hint and self.relay_map):
            raise ValueError("map_hint matches the drone's flooded map: it needs match_hint and relay_map")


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


class FormationModel(nn.Module):
    """Base class of every formation network: the pieces it is composed of, and message plumbing.

    From its ``ModelConfig``: ``encoding`` (``ObservationEncoding``: the scaled observation and its
    one-hots), ``relay`` (``RankRelay`` or ``MapRelay``, or None: what messages carry after their
    learned part), ``hint`` (``SlotHint`` or ``MatchHint``, or None). ``encode_observation`` joins
    them into the network input ``o_i``; ``finish`` appends the relay's channels to the message.
    None of them has weights, so a policy file's ``state_dict`` holds the subclass's networks
    alone. Subclasses implement ``forward``."""

    uses_messages = True
    relay_only = False  #: messages are only the relayed consensus (no learned part)

    def __init__(self, n_max: int, config: ModelConfig | None = None):
        super().__init__()
        self.n_max, self.config = n_max, config or ModelConfig()
        c = self.config
        relayed = bool(c.relay_rank) or bool(c.relay_map)
        #: size of the learned part of a message; ``message_size`` is what is sent (learned part,
        #: then the relay's channels: ``RELAY_CHANNELS`` or the map's ``3 n_max``)
        self.learned_size = c.message_size if self.uses_messages and not self.relay_only else 0
        self.relay = None
        if self.uses_messages and (relayed or self.relay_only):
            self.relay = (MapRelay if c.relay_map else RankRelay)(n_max, offset=self.learned_size)
        self.message_size = self.learned_size + (self.relay.channels if self.relay is not None else 0)
        #: the local-rank one-hot is an input: asked for, or the fallback of a relay or slot hint without messages
        self.local_rank_input = bool(c.rank_feature) or ((relayed or bool(c.slot_hint)) and self.relay is None)
        self.encoding = ObservationEncoding(n_max, c.agent_id, self.local_rank_input)
        self.hint = (SlotHint(n_max, c.slot_spacing, c.slot_shape) if c.slot_hint
                     else MatchHint(n_max, c.slot_spacing, c.slot_shape) if c.match_hint else None)
        self.obs_size = (self.encoding.size + (2 * n_max if self.relay is not None else 0)
                         + (SLOT_HINT_FEATURES if self.hint is not None else 0))
        #: inputs switched off at inference, for ablations (``consdecaf.ablation``): "hint" (the slot or
        #: match hint reads zero), "relay" (relayed rank and size replaced by the drone's local
        #: estimates: rank among and count of what it sees), "rank" (the local-rank one-hot reads zero)
        self.ablations: frozenset[str] = frozenset()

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
            if self.relay is not None:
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
        """``o_i (B, A, obs_size)``: the observation encoding, then the relayed rank and size as
        one-hots (``relay``), then the hint (``hint``). ``agent_index (B, A)`` overrides the slot
        index (a single drone in flight passes its own)."""
        if agent_index is None and obs.derived is not None and "features" in obs.derived:
            return obs.derived["features"]
        rank = local_rank(obs) if self.local_rank_input else None
        parts = [self.encoding(obs, agent_index, rank, rank_on="rank" not in self.ablations)]
        size = None
        if self.relay is not None:
            act = obs.active.unsqueeze(-1).to(obs.own.dtype)
            rank, size, _ = self._relayed(obs, agent_index)
            parts += [nn.functional.one_hot(rank, self.n_max).to(obs.own.dtype) * act,
                      nn.functional.one_hot(size - 1, self.n_max).to(obs.own.dtype) * act]
        if self.hint is not None:  # the rank above: relayed, or the local one without messages
            size = size if size is not None else self._swarm_size(obs, agent_index)
            if self.config.map_hint:
                point = obs.own_point if obs.own_point is not None else self.own_point(obs, agent_index)
            else:
                point = self.hint.point(obs, rank, size)
            parts.append(self.hint.features(obs, point, off="hint" in self.ablations))
        return torch.cat(parts, dim=-1)

    def _swarm_size(self, obs: Observation, agent_index: torch.Tensor | None = None) -> torch.Tensor:
        """``(B, A)`` the swarm size a drone estimates: relayed with the relay, else itself plus its
        visible neighbours."""
        if self.relay is not None:
            return self._relayed(obs, agent_index)[1]
        return (obs.visible.sum(-1) + 1).clamp(max=self.n_max)

    def own_point(self, obs: Observation, agent_index: torch.Tensor | None = None) -> torch.Tensor:
        """``match_hint``: each drone's own formation point ``(B, A, 2)`` relative to the destination
        for the swarm size it estimates, solved afresh: ``matched_point`` of what it sees, or with
        ``map_hint`` ``map_point`` of its whole map (the "relay" ablation: what it sees)."""
        if not self.config.map_hint or "relay" in self.ablations:
            return self.hint.solve(obs, self._swarm_size(obs, agent_index))
        from consdecaf.controllers import map_point

        if agent_index is None:
            B, A = obs.active.shape
            agent_index = torch.arange(A, device=obs.own.device).expand(B, A)
        _, size, channels = self._relayed(obs, agent_index)
        table = channels.view(*channels.shape[:2], self.n_max, 3)
        if obs.own_message is not None and obs.own_message.shape[-1] >= channels.shape[-1]:
            # its own row as it sent it a period ago, as old as the rows its neighbours have of
            # themselves: two drones that see each other then solve the very same problem (with
            # its position now against theirs a period old, two drones in one spot each took the
            # point for itself, and neither moved on)
            sent = obs.own_message[..., -channels.shape[-1]:].view(table.shape)
            own = agent_index.long()[..., None, None].expand(*agent_index.shape, 1, 3)
            mine = torch.gather(sent, -2, own)
            table = torch.where(mine[..., 2:] > 0, table.scatter(-2, own, mine), table)
        return map_point(table, agent_index, self.hint.targets[size], self.hint.valid[size])

    def _relayed(self, obs: Observation, agent_index: torch.Tensor | None = None):
        """``(rank, size, relayed channels to send)`` of ``obs`` from ``relay``, computed once per
        forward: ``encode_observation`` needs rank and size for the one-hots and ``finish`` the
        channels to send. The cache is matched by the identity of ``obs`` and dropped by
        ``finish``, so it never outlives one forward."""
        if agent_index is None and obs.derived is not None and "channels" in obs.derived:
            return obs.derived["rank"], obs.derived["size"], obs.derived["channels"]
        cached = getattr(self, "_relay_cache", None)
        if cached is not None and cached[0] is obs:
            return cached[1]
        result = self.relay(obs, agent_index)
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

    def act(self, obs: Observation, agent_index: torch.Tensor | None = None):
        """``(action_mean, next_message)`` of ``forward``: what a drone needs for one step (a
        rollout, an evaluation). A model may skip what only training reads."""
        action_mean, next_message, _, _ = self(obs, agent_index)
        return action_mean, next_message

    def train_outputs(self, obs: Observation):
        """``(action_mean, global_estimate)`` of ``forward``: what the PPO update's losses read
        (``training.mappo.update``). A model may skip the message and ``h``."""
        action_mean, _, _, global_estimate = self(obs)
        return action_mean, global_estimate

    def finish(self, obs: Observation, action_mean, next_message, *outputs):
        """Zero every per-agent output in inactive slots (paper: inactive drones are all-zero), and
        append the relay's channels to the message when there is a ``relay``."""
        if self.relay is not None and next_message is not None:
            relayed = self._relayed(obs)[2]
            next_message = torch.cat([next_message, relayed.to(next_message.dtype)], dim=-1)
        self._relay_cache = None  # the forward is over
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
