"""The MAPPO update (paper eqs. 5, 6, 16), read top to bottom.

Shared parameters: one actor network for every agent, one centralized critic on the global state.
The paper's reward is shared by the swarm, so the critic gives one value per environment step and
its advantage is every active agent's advantage. With ``EnvConfig.local_reward`` each agent has its
own reward; the critic then gives one value per agent slot, GAE runs per agent and each agent gets
its own advantage. Per minibatch of environment steps:

    ratio      = exp(log π(u|z) - log π_old(u|z))                    per active agent
    L_clip     = -min(ratio * A, clip(ratio, 1 - ε, 1 + ε) * A)       eq. (5)
    L_value    = max((V - R)², (V_old + clip(V - V_old, ±ε_v) - R)²)  eq. (5), normalised targets
    entropy    = H(π(.|z))                                           eq. (6)
    L_aux      = the model's CE loss (eq. 12) or reconstruction loss  eq. (16)
    loss       = L_clip + c_v L_value - α entropy + c_ce L_aux

Losses and advantages ignore inactive agent slots. The CE module only receives ``L_aux``
gradients: ConsMAC detaches ``h`` where the policy uses it.
"""

from __future__ import annotations

import torch
from torch import nn

from training.rollout import stored_observation


def gae(rewards, values, dones, last_value, gamma: float, lam: float):
    """Generalised advantage estimation over ``(T, B)`` tensors.

    ``dones[t]`` = the episode ended after step t (no bootstrap across it). Returns
    ``(advantages, returns)`` with ``returns = advantages + values``."""
    T = rewards.shape[0]
    if rewards.dim() > dones.dim():  # per-agent rewards (T, B, A), episodes end for all agents
        dones = dones.unsqueeze(-1)
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in reversed(range(T)):
        next_value = last_value if t == T - 1 else values[t + 1]
        nonterminal = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_value * nonterminal - values[t]
        last = delta + gamma * lam * nonterminal * last
        advantages[t] = last
    return advantages, advantages + values


def clipped_surrogate(ratio, advantages, clip: float):
    """Elementwise PPO clipped objective loss (eq. 5), to be averaged: ``-min(r A, clip(r) A)``."""
    return -torch.min(ratio * advantages, ratio.clamp(1.0 - clip, 1.0 + clip) * advantages)


def clipped_value_loss(value, old_value, target, clip: float):
    """Elementwise clipped value loss (eq. 5): ``max((V-R)², (V_old + clip(V-V_old) - R)²)``."""
    clipped = old_value + (value - old_value).clamp(-clip, clip)
    return torch.max((value - target).square(), (clipped - target).square())


class ValueNorm(nn.Module):
    """Running mean and variance of the value targets (MAPPO's value normalisation)."""

    def __init__(self, beta: float = 0.999):
        super().__init__()
        self.beta = beta
        self.register_buffer("mean", torch.zeros(()))
        self.register_buffer("mean_sq", torch.zeros(()))
        self.register_buffer("debias", torch.zeros(()))

    def update(self, x: torch.Tensor) -> None:
        self.update_moments(x.mean(), x.square().mean())

    def update_moments(self, mean: torch.Tensor, mean_sq: torch.Tensor) -> None:
        """One step of the running statistics with a batch's mean and mean square."""
        b = self.beta
        self.mean.mul_(b).add_(mean * (1 - b))
        self.mean_sq.mul_(b).add_(mean_sq * (1 - b))
        self.debias.mul_(b).add_(1 - b)

    def stats(self):
        d = self.debias.clamp_min(1e-5)
        mean, mean_sq = self.mean / d, self.mean_sq / d
        return mean, (mean_sq - mean.square()).clamp_min(1e-4).sqrt()

    def normalize(self, x):
        mean, std = self.stats()
        return (x - mean) / std

    def denormalize(self, x):
        mean, std = self.stats()
        return x * std + mean


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


def mean_std(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and (unbiased) standard deviation: how a minibatch's advantages are normalised."""
    return x.mean(), x.std()


def update(model, critic, optimizer, steps: dict, cfg, sigma_fn, value_norm: ValueNorm,
           generator: torch.Generator | None = None, sync_gradients=None, advantage_stats=mean_std) -> dict:
    """One MAPPO update on a rollout from ``training.rollout.collect``. Returns mean loss terms.
    The critic predicts value targets normalised by ``value_norm``, which the update advances.
    ``sync_gradients(params)``: called after every backward pass, before the gradient clip (data-
    parallel training averages the ranks' gradients there, ``training.distributed``);
    ``advantage_stats(x)``: the ``(mean, std)`` a minibatch's advantages are normalised with (data-
    parallel: those of every rank's minibatch together)."""
    # --- advantages and returns (real units), then flatten (T, B) → N env-steps
    real_values = value_norm.denormalize(steps["values"])
    real_last = value_norm.denormalize(steps["last_value"])
    dones = steps["dones"]
    per_agent = steps["rewards"].dim() == 3  # (T, B, A): per-agent rewards and values
    if per_agent:  # a slot that drops out ends its own episode there (no bootstrap from a dead slot)
        gone = torch.zeros_like(steps["rewards"])
        gone[:-1] = (~steps["active"][1:]).to(gone.dtype)
        dones = torch.maximum(dones.unsqueeze(-1), gone)
    advantages, returns = gae(steps["rewards"], real_values, dones, real_last, cfg.gamma, cfg.gae_lambda)
    value_norm.update(returns[steps["active"]] if per_agent else returns)
    old_values, targets = value_norm.normalize(real_values), value_norm.normalize(returns)
    flat = lambda x: x.flatten(0, 1)  # noqa: E731
    # the whole batch's weight-free inputs computed once, not per minibatch (most by the rollout)
    obs = model.precompute(stored_observation(steps, model.message_size))
    state, actions, old_logprobs = flat(steps["state"]), flat(steps["actions"]), flat(steps["logprobs"])
    advantages, targets, old_values = flat(advantages), flat(targets), flat(old_values)

    N = state.shape[0]
    size = max(1, N // cfg.minibatches)
    params = [p for g in optimizer.param_groups for p in g["params"]]
    log = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "aux_loss": 0.0, "approx_kl": 0.0, "clipfrac": 0.0}
    count = aux_count = 0
    for epoch in range(cfg.epochs):
        if epoch and epoch == cfg.ce_epochs:  # the CE module is fixed from here on
            obs = model.freeze_auxiliary(obs)
        order = torch.randperm(N, generator=generator, device="cpu").to(state.device)
        for start in range(0, N - size + 1, size):
            idx = order[start:start + size]
            mb_obs = obs.rows(idx)
            active = mb_obs.active
            mean, estimate = model.train_outputs(mb_obs)
            dist = torch.distributions.Normal(mean, sigma_fn())
            logprob = dist.log_prob(actions[idx]).sum(-1)  # (mb, A)
            entropy = dist.entropy().sum(-1)
            log_ratio = logprob - old_logprobs[idx]
            ratio = log_ratio.exp()
            mb_adv = advantages[idx]
            # advantages normalised per minibatch: over its active agent slots, or (shared reward: one
            # advantage per agent) over its env steps
            adv_mean, adv_std = advantage_stats(mb_adv[active] if per_agent else mb_adv)
            mb_adv = (mb_adv - adv_mean) / (adv_std + 1e-8)
            if not per_agent:
                mb_adv = mb_adv.unsqueeze(-1).expand_as(ratio)
            policy_loss = masked_mean(clipped_surrogate(ratio, mb_adv, cfg.clip), active)
            entropy_loss = masked_mean(entropy, active)
            value = critic(state[idx])
            value_loss = clipped_value_loss(value, old_values[idx], targets[idx], cfg.value_clip)
            value_loss = 0.5 * (masked_mean(value_loss, active) if per_agent else value_loss.mean())
            aux = model.auxiliary_loss(estimate, mb_obs)
            aux_loss = aux if aux is not None else value.new_zeros(())
            aux_count += aux is not None
            loss = policy_loss + cfg.value_coef * value_loss - cfg.entropy_coef * entropy_loss + cfg.ce_coef * aux_loss

            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if sync_gradients is not None:
                sync_gradients(params)
            nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
            optimizer.step()
            with torch.no_grad():
                log["policy_loss"] += float(policy_loss)
                log["value_loss"] += float(value_loss)
                log["entropy"] += float(entropy_loss)
                log["aux_loss"] += float(aux_loss)
                log["approx_kl"] += float(masked_mean((ratio - 1) - log_ratio, active))
                log["clipfrac"] += float(masked_mean(((ratio - 1).abs() > cfg.clip).float(), active))
            count += 1
    out = {k: v / max(count, 1) for k, v in log.items()}
    out["aux_loss"] = log["aux_loss"] / max(aux_count, 1)  # over the minibatches that had one
    return out
