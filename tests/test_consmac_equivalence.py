"""ConsMAC's faster forward and update against the computation they replaced.

``reference_*`` below is ConsMAC's forward as it was before the update was made cheaper (main at
4928287, ``consdecaf/models/consmac.py``), kept here and not in the package: the per-receiver and
whole-swarm attention, the CE module and the frozen ``h`` of ``ce_epochs``. Every test compares
the package's ConsMAC with it on random inputs with fixed seeds, outputs and gradients, and a whole
PPO update; ``tests/data/shipped_policy_outputs.json`` holds what the shipped policies computed on
fixed observations with that commit (``shipped_policy_probe``; regenerate only on purpose).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from torch import nn

from consdecaf.models import ModelConfig, build_model
from consdecaf.models.base import FormationModel, whole_swarms
from consdecaf.models.consmac import ConsMAC
from consdecaf.observation import Observation
from training.env import FormationEnv

EXPECTED = Path(__file__).parent / "data" / "shipped_policy_outputs.json"
SHIPPED = ("consmac_n7_ce1.pt", "student_spawn_5to8.pt", "mappo_af_5to8.pt")


# --------------------------------------------------------------------------- the reference
def reference_forward(model, obs: Observation, agent_index=None):
    o = model.encode_observation(obs, agent_index)
    frozen = obs.derived.get("h") if obs.derived is not None and agent_index is None else None
    if frozen is not None:
        h, estimate = frozen, None
    else:
        h, estimate = reference_consensus(model, obs, o)
    h_pe = h.detach() if model.with_ce else h
    w = torch.sigmoid(model.weight_encoder(o))
    next_message = model.observation_encoder(o) + w * h_pe
    action_mean = model.executor(next_message)
    return model.finish(obs, action_mean, next_message, h, estimate)


def reference_consensus(model, obs, o):
    B, A = obs.active.shape
    own_msg, _ = model.received_messages(obs)
    mem = model.memory_updater(torch.cat([own_msg, o], dim=-1))
    h = reference_attend(model, obs, mem).view(B, A, model.learned_size)
    estimate = None
    if model.global_estimator is not None:
        estimate = torch.log_softmax(model.global_estimator(h), dim=-1)
    return h, estimate


def reference_freeze(model, obs):
    if not model.with_ce:
        return obs
    with torch.no_grad():
        h, _ = reference_consensus(model, obs, model.encode_observation(obs))
    return replace(obs, derived={**(obs.derived or {}), "h": h})


def reference_attend(model, obs, mem, swarms=None):
    B, A, M = mem.shape
    K, N = model.n_max - 1, B * A
    de, att = model.distance_encoder, model.attention
    H, dh = att.heads, att.head_dim

    def split(layer):
        w_m, w_phi = layer.weight[:, :M], layer.weight[:, M:]
        return w_m, (w_phi @ de.weight).squeeze(-1), w_phi @ de.bias + layer.bias

    (qm, _, qc), (km, ks, _), (vm, vs, vc) = split(att.w_q), split(att.w_k), split(att.w_v)
    if whole_swarms(obs) if swarms is None else swarms:
        sees, dist = model.swarm_pairs(obs)
        heads = lambda x: x.view(B, A, H, dh).transpose(1, 2)  # noqa: E731
        q = heads(nn.functional.linear(mem, qm) + qc)
        sent = obs.own_message[..., :M]
        own_score = (q * heads(nn.functional.linear(mem, km))).sum(-1, keepdim=True)
        dist = dist.unsqueeze(1)
        scores = q @ heads(nn.functional.linear(sent, km)).transpose(-1, -2) + dist * (q @ ks.view(H, dh, 1))
        scores = scores.masked_fill(~sees.unsqueeze(1), float("-inf"))
        weights = torch.softmax(torch.cat([own_score, scores], dim=-1) / dh ** 0.5, dim=-1)
        own_w, nbr_w = weights[..., :1], weights[..., 1:]
        out = own_w * heads(nn.functional.linear(mem, vm)) + nbr_w @ heads(nn.functional.linear(sent, vm))
        out = out + (nbr_w * dist).sum(-1, keepdim=True) * vs.view(H, 1, dh) + vc.view(H, 1, dh)
        return att.w_o(out.transpose(1, 2).reshape(B * A, H * dh))
    q = (nn.functional.linear(mem, qm) + qc).view(N, 1, H, dh)
    k = torch.cat([nn.functional.linear(mem, km).unsqueeze(2), model.project_received(obs, km)], dim=2)
    v = torch.cat([nn.functional.linear(mem, vm).unsqueeze(2), model.project_received(obs, vm)], dim=2)
    d = torch.cat([torch.zeros_like(obs.distance[..., :1]), obs.distance], dim=-1).view(N, 1 + K, 1)
    scores = (q * k.view(N, 1 + K, H, dh)).sum(-1) + d * (q.view(N, H, dh) * ks.view(H, dh)).sum(-1).unsqueeze(1)
    mask = model.token_mask(obs).view(N, 1 + K, 1)
    weights = torch.softmax((scores / dh ** 0.5).masked_fill(~mask, float("-inf")), dim=1)
    out = (weights.unsqueeze(-1) * v.view(N, 1 + K, H, dh)).sum(1)
    out = out + (weights * d).sum(1).unsqueeze(-1) * vs.view(H, dh) + vc.view(H, dh)
    return att.w_o(out.reshape(N, H * dh))


class ReferenceConsMAC(ConsMAC):
    """ConsMAC whose forward is the reference: the same weights, the old computation; ``act`` and
    ``train_outputs`` pick from that forward (``FormationModel``'s), as the rollout and the update
    did before they skipped outputs."""

    act, train_outputs = FormationModel.act, FormationModel.train_outputs

    def forward(self, obs, agent_index=None):
        return reference_forward(self, obs, agent_index)

    def freeze_auxiliary(self, obs):
        return reference_freeze(self, obs)


# --------------------------------------------------------------------------- inputs
RECIPE = ModelConfig(hidden=64, message_size=32, distance_code=8, heads=4, relay_map=True, match_hint=True)
SMALL = ModelConfig(hidden=16, message_size=8, distance_code=4, heads=2)


def _pair(config, n_max, name="consmac", seed=0):
    torch.manual_seed(seed)
    model = build_model(name, n_max, config)
    reference = ReferenceConsMAC(n_max, config) if name == "consmac" else None
    if reference is None:  # consmac_no_ce: the same class, its ``with_ce`` off
        from consdecaf.models.consmac import ConsMACNoCE

        class ReferenceNoCE(ConsMACNoCE):
            forward, freeze_auxiliary = ReferenceConsMAC.forward, ReferenceConsMAC.freeze_auxiliary
            act, train_outputs = FormationModel.act, FormationModel.train_outputs

        reference = ReferenceNoCE(n_max, config)
    gen = torch.Generator().manual_seed(seed + 100)
    with torch.no_grad():  # biases start at zero; random ones, so that a bias computed wrong shows
        for n, p in model.named_parameters():
            if n.endswith("bias"):
                p.copy_(torch.randn(p.shape, generator=gen) * 0.1)
    reference.load_state_dict(model.state_dict())
    return model, reference


def _swarm_obs(model, n_max, agents, num_envs=5, steps=3, seed=1, delta_obs=1.5):
    """Observations a few steps into an episode (messages exchanged), random actions; some agents
    miss some neighbours at this range, and slots past ``agents`` are inactive."""
    env = FormationEnv(num_envs=num_envs, seed=seed, n_max=n_max, agents=(agents, agents), delta_obs=delta_obs)
    gen = torch.Generator().manual_seed(seed)
    obs = env.reset()
    with torch.no_grad():
        for _ in range(steps):
            _, message, _, _ = model(obs)
            obs, *_ = env.step(torch.rand(num_envs, n_max, 2, generator=gen) - 0.5, message)
    # random messages, so that the learned channels are not all near zero (relay channels kept)
    L = model.learned_size
    own = obs.own_message.clone()
    own[..., :L] = torch.randn(own[..., :L].shape, generator=gen) * obs.active.unsqueeze(-1)
    from consdecaf.models.base import gather_senders

    return replace(obs, own_message=own, messages=gather_senders(own, obs.neighbour_index, obs.visible))


def _close(a, b, what, atol=1e-5, rtol=1e-4):
    assert (a is None) == (b is None), what
    if a is not None:
        torch.testing.assert_close(a, b, atol=atol, rtol=rtol, msg=lambda m: f"{what}: {m}")


def _grads(model, outputs):
    """Gradients of a fixed random functional of every output, for every parameter."""
    model.zero_grad(set_to_none=True)
    total = 0
    for i, o in enumerate(outputs):
        if o is not None and o.requires_grad:
            w = torch.randn(o.shape, generator=torch.Generator().manual_seed(10 + i))
            total = total + (o * w).sum()
    total.backward()
    return {n: (torch.zeros_like(p) if p.grad is None else p.grad.clone()) for n, p in model.named_parameters()}


# --------------------------------------------------------------------------- forward
@pytest.mark.parametrize("config,n_max,agents", [(RECIPE, 8, 7), (SMALL, 6, 4)], ids=["n7_recipe", "small"])
@pytest.mark.parametrize("name", ["consmac", "consmac_no_ce"])
def test_forward_and_gradients_equal_the_reference(name, config, n_max, agents):
    model, reference = _pair(config, n_max, name)
    obs = _swarm_obs(model, n_max, agents)
    assert whole_swarms(obs) and (~obs.visible & obs.active.unsqueeze(-1)).any()
    pre = model.precompute(obs)
    rows = torch.tensor([4, 0, 2])
    cases = {"raw": obs, "precomputed": pre, "minibatch": pre.rows(rows),
             "frozen": model.freeze_auxiliary(pre).rows(rows),
             "frozen in chunks": model.freeze_auxiliary(pre, chunk=2).rows(rows)}
    for what, o in cases.items():
        ref_o = reference.freeze_auxiliary(reference.precompute(obs)).rows(rows) if "frozen" in what else o
        new, old = model(o), reference(ref_o)
        for i, (a, b) in enumerate(zip(new, old)):
            _close(a, b, f"{what} output {i}")
        g_new, g_old = _grads(model, new), _grads(reference, old)
        for n in g_new:
            _close(g_new[n], g_old[n], f"{what} grad {n}", atol=1e-5, rtol=1e-3)


@pytest.mark.parametrize("config,n_max,agents", [(RECIPE, 8, 7), (SMALL, 6, 4)], ids=["n7_recipe", "small"])
@pytest.mark.parametrize("name", ["consmac", "consmac_no_ce"])
def test_the_rollout_and_update_outputs_equal_the_reference_forward(name, config, n_max, agents):
    """``act`` (the rollout's: no global estimate) and ``train_outputs`` (the update's: no message,
    no ``h``) against the reference forward's outputs, and ``train_outputs``' gradients."""
    model, reference = _pair(config, n_max, name)
    obs = _swarm_obs(model, n_max, agents)
    pre, rows = model.precompute(obs), torch.tensor([4, 0, 2])
    with torch.no_grad():
        for what, o in {"raw": obs, "precomputed": pre}.items():
            (mean, message), old = model.act(o), reference(o)
            _close(mean, old[0], f"{what} act mean", atol=1e-6)
            _close(message, old[1], f"{what} act message", atol=1e-6)
    for what, o in {"minibatch": pre.rows(rows), "frozen": model.freeze_auxiliary(pre).rows(rows)}.items():
        new, old = model.train_outputs(o), reference.train_outputs(o)
        for i, (a, b) in enumerate(zip(new, old)):
            _close(a, b, f"{what} train output {i}", atol=1e-6)
        g_new, g_old = _grads(model, new), _grads(reference, old)
        assert any(g.abs().sum() > 0 for g in g_new.values())
        for n in g_new:
            _close(g_new[n], g_old[n], f"{what} grad {n}", atol=1e-5, rtol=1e-3)


@pytest.mark.parametrize("config,n_max,agents", [(RECIPE, 8, 7), (SMALL, 6, 4)], ids=["n7_recipe", "small"])
def test_one_drone_in_flight_equals_the_reference(config, n_max, agents):
    """Flight: a batch of one, the received messages as copies, the drone's id passed."""
    model, reference = _pair(config, n_max)
    obs = _swarm_obs(model, n_max, agents)
    with torch.no_grad():
        for b, i in ((0, 0), (3, agents - 1), (4, 2)):
            one = obs.select((slice(b, b + 1), slice(i, i + 1)))
            index = torch.tensor([[i]])
            for k, (a, c) in enumerate(zip(model(one, index), reference(one, index))):
                _close(a, c, f"drone {b},{i} output {k}")


def test_the_swarm_attention_equals_the_reference_per_receiver_attention():
    """Both layouts of the package's attention against the reference's per-receiver form."""
    model, reference = _pair(RECIPE, 8)
    obs = _swarm_obs(model, 8, 7)
    mem = torch.randn(5, 8, model.learned_size, generator=torch.Generator().manual_seed(3))
    ref = reference_attend(reference, obs, mem, swarms=False)
    act = obs.active.flatten()
    _close(model._attend(obs, mem)[act], ref[act], "swarm layout")
    one = obs.select((slice(2, 3), slice(1, 2)))
    _close(model._attend(one, mem[2:3, 1:2]), reference_attend(reference, one, mem[2:3, 1:2]), "one drone")


# --------------------------------------------------------------------------- the update
def test_a_ppo_update_ends_where_the_reference_update_ends():
    """One whole update of the n7 recipe's shape (CE trained in the first epoch, then frozen):
    every parameter ends within float tolerance of the update run through the reference."""
    from consdecaf.models import Critic
    from training import mappo
    from training.config import TrainConfig
    from training.rollout import collect

    cfg = TrainConfig(algo="consmac", num_envs=4, epochs=3, ce_epochs=1, minibatches=2, lr=3e-3,
                      model=RECIPE.__dict__, env=dict(n_max=8, agents=(7, 7), delta_obs=2.0, episode_length=6,
                                                      local_reward=5.0))
    ends = []
    for cls in ("new", "reference"):
        model, reference = _pair(cfg.model, 8)
        net = model if cls == "new" else reference
        torch.manual_seed(1)
        env = FormationEnv(cfg.env, num_envs=cfg.num_envs, seed=0)
        critic = Critic(env.state_size, cfg.model.hidden, env.n_max)
        opt = torch.optim.Adam([*net.parameters(), *critic.parameters()], lr=cfg.lr)
        steps, _ = collect(env, net, critic, torch.tensor(0.5), cfg.action_scale, cfg.reward_scale)
        log = mappo.update(net, critic, opt, steps, cfg, lambda: torch.tensor(0.5), mappo.ValueNorm(),
                           torch.Generator().manual_seed(0))
        ends.append(({n: p.detach().clone() for n, p in net.named_parameters()}, log, steps))
    (new, log_new, steps_new), (old, log_old, steps_old) = ends
    for k in ("actions", "logprobs", "own_message"):
        _close(steps_new[k], steps_old[k], f"rollout {k}")
    for n in new:
        _close(new[n], old[n], f"parameter {n}", atol=1e-5, rtol=1e-4)
    for k in log_new:
        assert log_new[k] == pytest.approx(log_old[k], rel=1e-4, abs=1e-6), k


# --------------------------------------------------------------------------- shipped policies
def shipped_policy_probe(name: str, steps: int = 4) -> dict:
    """What a shipped policy computes on fixed observations: its network's outputs over a few steps
    of two 7-drone episodes driven by seeded random actions (its own messages fed back), then each
    drone of the second episode alone, as in flight. Sums of the messages and ``h`` stand for them."""
    from consdecaf.policy import BUNDLED_DIR, load_policy

    policy = load_policy(BUNDLED_DIR / name)
    model = policy.model
    n_max = model.n_max
    env = FormationEnv(num_envs=2, seed=3, n_max=n_max, agents=(7, 7),
                       delta_obs=float(policy.env_config.get("delta_obs", 3.0)))
    gen = torch.Generator().manual_seed(5)
    out: dict[str, list] = {"mean": [], "message": [], "h": [], "estimate": [], "one_drone": []}
    obs = env.reset()
    with torch.no_grad():
        for _ in range(steps):
            mean, message, h, estimate = model(obs)
            out["mean"].append(mean.tolist())
            for key, value in (("message", message), ("h", h), ("estimate", estimate)):
                if value is not None:
                    w = torch.arange(value.shape[-1], dtype=value.dtype).sin()
                    out[key].append([value.sum(-1).tolist(), (value * w).sum(-1).tolist()])
            obs, *_ = env.step(torch.rand(mean.shape, generator=gen) - 0.5, message)
        for i in range(7):
            one = model(obs.select((slice(1, 2), slice(i, i + 1))), torch.tensor([[i]]))
            out["one_drone"].append(one[0].flatten().tolist() + ([] if one[1] is None else [float(one[1].sum())]))
    return out


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_policies_compute_what_they_computed_before(name):
    expected = json.loads(EXPECTED.read_text())[name]
    got = shipped_policy_probe(name)
    for key in expected:
        assert (len(got[key]) == 0) == (len(expected[key]) == 0), key
        if expected[key]:
            torch.testing.assert_close(torch.tensor(got[key]), torch.tensor(expected[key]), atol=2e-5, rtol=1e-4,
                                       msg=lambda m: f"{name} {key}: {m}")
