"""Rollouts: one synchronous episode per environment, every agent in one batched forward per step.

The stored batch holds exactly what the update needs to recompute the policy: each step's local
observation fields, the messages agents had received (stored as the senders' messages plus the
neighbour index, and gathered again in the update — received messages are inputs, no BPTT), the
critic's global state, actions, log-probabilities, values, rewards and done flags.
"""

from __future__ import annotations

import torch

from consdecaf.models.base import gather_senders, whole_swarms
from consdecaf.observation import Observation

# Observation fields kept per step (global_obs is the CE label; own_message the sent messages).
OBS_FIELDS = ("own", "neighbours", "visible", "distance", "neighbour_index", "active", "own_message", "global_obs")


def observation_from(fields: dict[str, torch.Tensor], message_size: int,
                     derived: dict[str, torch.Tensor] | None = None) -> Observation:
    """Rebuild an ``Observation`` from stored fields (a minibatch of env-steps); ``own_point`` is
    taken when stored (models with the match hint, see ``collect``). ``derived`` is what the
    rollout's model computed from each observation alone (``collect``); with it a batch of whole
    swarms needs no gathered copies of the messages (the models read their senders' rows)."""
    own_message = fields["own_message"] if message_size else None
    obs = Observation(own=fields["own"], neighbours=fields["neighbours"], visible=fields["visible"],
                      distance=fields["distance"], neighbour_index=fields["neighbour_index"],
                      active=fields["active"], own_message=own_message, global_obs=fields["global_obs"],
                      own_point=fields.get("own_point"), derived=derived)
    if message_size and (derived is None or not whole_swarms(obs)):
        obs.messages = gather_senders(own_message, fields["neighbour_index"], fields["visible"])
    return obs


DERIVED = "derived."  #: prefix of the rollout's stored ``Observation.derived`` entries


def stored_observation(steps: dict[str, torch.Tensor], message_size: int) -> Observation:
    """The ``(T * B, ...)`` observation of a rollout from ``collect``, with what its model derived."""
    flat = {k: v.flatten(0, 1) for k, v in steps.items() if k in (*OBS_FIELDS, "own_point") or k.startswith(DERIVED)}
    derived = {k[len(DERIVED):]: v for k, v in flat.items() if k.startswith(DERIVED)}
    return observation_from(flat, message_size, derived or None)


def collect(env, model, critic, sigma: torch.Tensor, action_scale: float, reward_scale: float):
    """Run one episode in every env. Returns ``(steps dict of (T, B, ...) tensors, episode stats)``."""
    obs = env.reset()
    T = env.config.episode_length
    B, A = obs.active.shape
    M = model.message_size
    store: dict[str, list] = {k: [] for k in (*OBS_FIELDS, "state", "actions", "logprobs", "values", "rewards", "dones")}
    if model.config.match_hint:  # solve each drone's matching once; the update reads it back
        store["own_point"] = []
    derived: list[dict[str, torch.Tensor]] = []
    episode_return = torch.zeros(B, device=env.device)
    final = {}
    for _ in range(T):
        state = env.global_state()
        with torch.no_grad():
            if "own_point" in store:
                obs.own_point = model.own_point(obs)
                store["own_point"].append(obs.own_point)
            # what the forward computes from the observation alone (the encoded o_i, the relay),
            # once, kept for the update, which runs this batch through the network again
            pre = model.precompute(obs)
            derived.append(pre.derived)
            mean, message = model.act(pre)
            value = critic(state)
            dist = torch.distributions.Normal(mean, sigma)
            u = dist.sample()
            logp = dist.log_prob(u).sum(-1)
        for k in OBS_FIELDS:
            v = getattr(obs, k)
            if k == "own_message":
                v = v if v is not None else obs.own.new_zeros(B, A, M)
            store[k].append(v)
        obs, reward, done, info = env.step(u * action_scale, message)
        episode_return += reward
        if value.dim() == 2:  # per-agent values: learn from the per-agent rewards
            reward = info["agent_reward"]
        store["state"].append(state)
        store["actions"].append(u)
        store["logprobs"].append(logp)
        store["values"].append(value)
        store["rewards"].append(reward * reward_scale)
        store["dones"].append(done.to(reward.dtype))
        if "final" in info:
            final = info["final"]
    steps = {k: torch.stack(v) for k, v in store.items()}
    # the entries every step has (the first step, silent, is not a batch of whole swarms)
    for key in set.intersection(*(set(d) for d in derived)):
        steps[DERIVED + key] = torch.stack([d[key] for d in derived])
    with torch.no_grad():
        steps["last_value"] = critic(env.global_state())
    stats = {"return": float(episode_return.mean())}
    if final:
        stats.update(success=float(final["success"].float().mean()), metric=float(final["metric"].mean()),
                     hd=float(final["hd"].mean()), distance_to_destination=float(final["distance_to_destination"].mean()))
    return steps, stats
