"""The one builder of every drone's local state ``z_i`` (paper Sec. II), for training and flight alike.

``build_observation`` takes the world as tensors ``(batch, agents, ...)`` and returns, per agent:

* ``own`` ``(B, A, 4)``: own position relative to the destination, own velocity (ENU, m, m/s).
* ``neighbours`` ``(B, A, K, 6)`` with ``K = n_max - 1``: for each neighbour within ``delta_obs``
  (strictly closer, as in the paper), nearest first: relative position ``p_j - p_i`` (2),
  relative velocity ``v_j - v_i`` (2), distance (1) and a 1.0 "visible" flag; all zeros in the
  padding rows. ``visible (B, A, K)`` is the same flag as a boolean mask, ``distance (B, A, K)``
  and ``neighbour_index (B, A, K)`` (the neighbour's agent slot, -1 where not visible) are kept
  for the attention layers and the message gather.
* ``messages`` ``(B, A, K, M)``: the messages those neighbours sent at the previous step, and
  ``own_message (B, A, M)`` the agent's own previous message (zeros when no messages are used).
* ``global_obs`` ``(B, n_max, 4)``: the consensus label of eq. (12): every active agent's position
  relative to the destination and velocity, **sorted by x (east) ascending**, inactive agents as
  zero rows after them. Sorting by a world coordinate is an order every agent can infer from what
  it sees, unlike agent indices (see TRAINING-NOTES). It is the same for all agents of a swarm.

Inactive (dropped-out) agents are all-zero in every output and never visible to anyone.
A single drone in flight calls ``local_observation`` — itself plus what the link delivered —
which goes through this same function with a batch of one.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch

OWN_FEATURES = 4
NEIGHBOUR_FEATURES = 6


@dataclass
class Observation:
    """Local states of ``(B, A)`` agents; see the module docstring for each field's meaning."""

    own: torch.Tensor
    neighbours: torch.Tensor
    visible: torch.Tensor
    distance: torch.Tensor
    neighbour_index: torch.Tensor
    active: torch.Tensor
    messages: torch.Tensor | None = None
    own_message: torch.Tensor | None = None
    global_obs: torch.Tensor | None = None
    #: ``(B, A, 2)`` each drone's own formation point for a model's ``match_hint``, when already
    #: solved (a rollout stores it so that the update does not solve the same matchings again)
    own_point: torch.Tensor | None = None
    #: what a model computes from this observation alone, before any weight, keyed by name
    #: (``FormationModel.precompute``: the encoded ``o_i`` and the relayed rank, size and channels),
    #: when a training update has computed it once for a whole batch; it is the model's, not the drone's
    derived: dict[str, torch.Tensor] | None = None

    def flat(self) -> torch.Tensor:
        """The observation vector ``o_i`` ``(B, A, 4 + 6K)`` fed to the networks' MLPs."""
        return torch.cat([self.own, self.neighbours.flatten(-2)], dim=-1)

    def select(self, index) -> "Observation":
        """Index every per-agent field the same way (e.g. ``obs.select((0, 0))``)."""
        return self._index(index, per_swarm=False)

    def rows(self, index: torch.Tensor) -> "Observation":
        """The batch rows ``index`` (whole swarms, so ``global_obs`` too): a training minibatch."""
        return self._index(index, per_swarm=True)

    def _index(self, index, per_swarm: bool) -> "Observation":
        # a minibatch's rows: ``index_select`` copies them several times faster than ``v[index]``
        rows = isinstance(index, torch.Tensor) and index.dim() == 1 and index.dtype != torch.bool
        take = (lambda v: v.index_select(0, index)) if rows else (lambda v: v[index])  # noqa: E731
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None or (f.name == "global_obs" and not per_swarm):
                out[f.name] = None
            elif isinstance(value, dict):
                out[f.name] = {k: take(v) for k, v in value.items()}
            else:
                out[f.name] = take(value)
        return Observation(**out)


def observation_size(n_max: int) -> int:
    """Length of ``Observation.flat()`` for ``n_max`` agent slots."""
    return OWN_FEATURES + NEIGHBOUR_FEATURES * (n_max - 1)


def _check(delta_obs: float, n_max: int, agents: int) -> None:
    if not (isinstance(delta_obs, (int, float)) and delta_obs > 0):
        raise ValueError(f"delta_obs must be a positive distance in metres, got {delta_obs!r}")
    if agents > n_max:
        raise ValueError(f"n_max={n_max} is smaller than the number of agents ({agents})")


def build_observation(positions: torch.Tensor, velocities: torch.Tensor, active: torch.Tensor,
                      destination: torch.Tensor, delta_obs: float, n_max: int | None = None,
                      messages: torch.Tensor | None = None, with_global: bool = True) -> Observation:
    """Local state of every agent. See the module docstring.

    Args:
        positions, velocities: ``(B, A, 2)`` ENU.
        active: ``(B, A)`` bool.
        destination: ``(B, 2)`` or ``(2,)``.
        delta_obs: observation/communication range (m); neighbours strictly closer are visible.
        n_max: agent slots the networks are built for (default ``A``); pads to ``K = n_max - 1``.
        messages: ``(B, A, M)`` each agent's message from the previous step, or None.
        with_global: also build the consensus label ``global_obs``.
    """
    B, A, _ = positions.shape
    n_max = A if n_max is None else n_max
    _check(delta_obs, n_max, A)
    K = n_max - 1
    dtype, device = positions.dtype, positions.device
    act = active.to(torch.bool)
    actf = act.to(dtype).unsqueeze(-1)
    rel_dest = (positions - destination.reshape(-1, 1, 2)) * actf
    vel = velocities * actf
    own = torch.cat([rel_dest, vel], dim=-1)

    # Pairwise world with features first, (B, 4, i, j): agent j seen from agent i. Keeping x and y
    # in separate planes makes every op a plain elementwise kernel (this is the env's hot path).
    state_t = torch.cat([positions, velocities], dim=-1).transpose(1, 2)  # (B, 4, A)
    rel = state_t.unsqueeze(2) - state_t.unsqueeze(3)  # (B, 4, A, A)
    dist2 = rel[:, 0].square() + rel[:, 1].square()
    pair_ok = (dist2 < delta_obs * delta_obs) & act.unsqueeze(1) & act.unsqueeze(2)
    pair_ok &= ~torch.eye(A, dtype=torch.bool, device=device)
    key = dist2.masked_fill(~pair_ok, float("inf"))
    k_take = min(K, A)
    key_sorted, order = torch.sort(key, dim=-1)  # nearest first; invisible (inf) last
    key_sorted, order = key_sorted[..., :k_take], order[..., :k_take]
    visible = key_sorted < float("inf")
    visf = visible.to(dtype)
    rel_sorted = torch.gather(rel, 3, order.unsqueeze(1).expand(B, 4, A, k_take))  # (B, 4, A, k)
    d_sorted = key_sorted.masked_fill(~visible, 0.0).sqrt()
    nbr = torch.cat([rel_sorted * visf.unsqueeze(1), d_sorted.unsqueeze(1), visf.unsqueeze(1)], dim=1)
    nbr = nbr.permute(0, 2, 3, 1)  # (B, A, k, 6)
    index = order.masked_fill(~visible, -1)

    nbr_msgs = own_msg = None
    if messages is not None:
        own_msg = messages * actf
        batch = torch.arange(B, device=device).view(B, 1, 1)
        nbr_msgs = messages[batch, order] * visf.unsqueeze(-1)  # (B, A, k_take, M)

    if k_take < K:  # fewer agent slots than the networks expect: zero-pad
        pad = K - k_take
        nbr = torch.nn.functional.pad(nbr, (0, 0, 0, pad))
        visible = torch.nn.functional.pad(visible, (0, pad))
        d_sorted = torch.nn.functional.pad(d_sorted, (0, pad))
        index = torch.nn.functional.pad(index, (0, pad), value=-1)
        if nbr_msgs is not None:
            nbr_msgs = torch.nn.functional.pad(nbr_msgs, (0, 0, 0, pad))

    global_obs = global_observation(positions, velocities, act, destination, n_max) if with_global else None
    return Observation(own=own, neighbours=nbr, visible=visible, distance=d_sorted,
                       neighbour_index=index, active=act, messages=nbr_msgs, own_message=own_msg,
                       global_obs=global_obs)


def global_observation(positions: torch.Tensor, velocities: torch.Tensor, active: torch.Tensor,
                       destination: torch.Tensor, n_max: int | None = None) -> torch.Tensor:
    """Consensus label ``(B, n_max, 4)``: active agents sorted by x ascending, then zero rows."""
    B, A, _ = positions.shape
    n_max = A if n_max is None else n_max
    act = active.to(torch.bool)
    state = torch.cat([positions - destination.reshape(-1, 1, 2), velocities], dim=-1)
    key = torch.where(act, positions[..., 0], torch.full_like(positions[..., 0], float("inf")))
    order = torch.argsort(key, dim=-1)
    sorted_state = torch.gather(state, 1, order.unsqueeze(-1).expand(B, A, 4))
    sorted_active = torch.gather(act, 1, order)
    out = sorted_state * sorted_active.unsqueeze(-1).to(state.dtype)
    if A < n_max:
        out = torch.nn.functional.pad(out, (0, 0, 0, n_max - A))
    return out


def local_observation(own_position, own_velocity, neighbour_positions, neighbour_velocities,
                      destination, delta_obs: float, n_max: int, own_message=None,
                      neighbour_messages=None) -> Observation:
    """One drone's local state from what it knows: itself and what the link delivered.

    ``own_*`` are ``(2,)``, ``neighbour_*`` ``(k, 2)`` (any order, any range: those at or beyond
    ``delta_obs`` are dropped by the same rule as in training), messages ``(M,)`` / ``(k, M)``.
    Returns an ``Observation`` with batch and agent dimensions of size one, so the policy's
    batched forward serves flight unchanged. (``local_observations`` with one drone.)
    """
    return local_observations([own_position], [own_velocity], [neighbour_positions], [neighbour_velocities],
                              destination, delta_obs, n_max,
                              None if own_message is None else [own_message],
                              None if own_message is None else [neighbour_messages])


def local_observations(own_positions, own_velocities, neighbour_positions, neighbour_velocities,
                       destination, delta_obs: float, n_max: int, own_messages=None,
                       neighbour_messages=None) -> Observation:
    """The local states of ``B`` drones, each from what it alone knows, built at once: an
    ``Observation`` of batch ``B`` and agent size one, row ``b`` the one ``local_observation``
    builds for drone ``b`` (flight batches the decisions of the drones one process flies).

    Per drone ``b``: ``own_positions[b]``, ``own_velocities[b]`` ``(2,)``;
    ``neighbour_positions[b]``, ``neighbour_velocities[b]`` ``(k_b, 2)`` (any order, any range);
    with messages, ``own_messages[b]`` ``(M,)`` and ``neighbour_messages[b]`` ``(k_b, M)`` or None
    (nothing received: zeros). Drone ``b``'s world is itself in slot 0 and its neighbours after
    it (the nearest ``n_max - 1`` where more were heard), padded with inactive slots, so no drone
    sees another's neighbours.
    """
    B, K = len(own_positions), n_max - 1
    pos = np.zeros((B, n_max, 2), np.float32)
    vel = np.zeros((B, n_max, 2), np.float32)
    active = np.zeros((B, n_max), bool)
    use_messages = own_messages is not None
    if use_messages:
        M = int(np.asarray(own_messages[0]).shape[-1])
        msgs = np.zeros((B, n_max, M), np.float32)
    for b in range(B):
        own_p = np.asarray(own_positions[b], np.float32).reshape(2)
        nbr_p = np.asarray(neighbour_positions[b], np.float32).reshape(-1, 2)
        nbr_v = np.asarray(neighbour_velocities[b], np.float32).reshape(-1, 2)
        nbr_m = neighbour_messages[b] if use_messages else None
        if len(nbr_p) > K:  # more senders than slots: keep the nearest, as the builder would
            keep = np.argsort(np.linalg.norm(nbr_p - own_p, axis=-1), kind="stable")[:K]
            nbr_p, nbr_v = nbr_p[keep], nbr_v[keep]
            if nbr_m is not None:
                nbr_m = np.asarray(nbr_m, np.float32)[keep]
        k = len(nbr_p)
        pos[b, 0], pos[b, 1:k + 1] = own_p, nbr_p
        vel[b, 0], vel[b, 1:k + 1] = np.asarray(own_velocities[b], np.float32).reshape(2), nbr_v
        active[b, :k + 1] = True
        if use_messages:
            msgs[b, 0] = np.asarray(own_messages[b], np.float32).reshape(M)
            if nbr_m is not None and k:
                msgs[b, 1:k + 1] = np.asarray(nbr_m, np.float32).reshape(k, M)
    obs = build_observation(torch.from_numpy(pos), torch.from_numpy(vel), torch.from_numpy(active),
                            torch.as_tensor(destination, dtype=torch.float32), delta_obs, n_max=n_max,
                            messages=torch.from_numpy(msgs) if use_messages else None, with_global=False)
    return obs.select((slice(None), slice(0, 1)))
