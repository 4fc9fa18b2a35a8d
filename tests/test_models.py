"""Every registered model: shapes, masking, save/load, and the CE / PPO gradient separation."""

import pytest
import torch

from consdecaf.models import MODELS, ModelConfig, build_model, consensus_loss
from consdecaf.observation import Observation
from consdecaf.policy import load_policy, save_policy
from training.env import FormationEnv

N_MAX = 6
SMALL = ModelConfig(hidden=16, message_size=8, distance_code=4, heads=2)


def swarm_obs(model, n_agents=4, num_envs=3, seed=0, delta_obs=2.5):
    """An observation after one step, so that messages have been exchanged."""
    env = FormationEnv(num_envs=num_envs, seed=seed, n_max=N_MAX, agents=(n_agents, n_agents), delta_obs=delta_obs)
    obs = env.reset()
    with torch.no_grad():
        mean, message, _, _ = model(obs)
        obs, *_ = env.step(mean, message)
    return obs


def _fresh(name, **kw):
    torch.manual_seed(0)
    return build_model(name, N_MAX, ModelConfig(**{**SMALL.__dict__, **kw}))


@pytest.mark.parametrize("name", list(MODELS))
def test_output_shapes(name):
    model = _fresh(name)
    obs = swarm_obs(model)
    mean, message, h, estimate = model(obs)
    assert mean.shape == (3, N_MAX, 2)
    if model.message_size:
        assert message.shape == (3, N_MAX, model.learned_size + (2 if model.relay else 0))
        assert model.relay_only or h.shape[:2] == (3, N_MAX)
    else:
        assert message is None
    if estimate is not None:
        assert estimate.shape == (3, N_MAX, N_MAX * 4)
    assert torch.all(mean[~obs.active] == 0)  # inactive slots are all-zero


@pytest.mark.parametrize("name", list(MODELS))
@pytest.mark.parametrize("inputs", [{}, {"relay_rank": True, "slot_hint": True}, {"relay_map": True, "match_hint": True},
                                    {"agent_id": True, "rank_feature": True}])
def test_the_pieces_follow_the_config_and_hold_no_weights(name, inputs):
    from consdecaf.models.hints import MatchHint, SlotHint
    from consdecaf.models.relay import MapRelay, RankRelay

    model = _fresh(name, **inputs)
    relay = {"relay_rank": RankRelay, "relay_map": MapRelay}
    want = next((kind for key, kind in relay.items() if inputs.get(key)), RankRelay if model.relay_only else type(None))
    assert type(model.relay) is (want if model.uses_messages else type(None))   # mappo: the local rank instead
    hint = SlotHint if inputs.get("slot_hint") else MatchHint if inputs.get("match_hint") else type(None)
    assert type(model.hint) is hint
    assert model.encoding.agent_id == bool(inputs.get("agent_id"))
    assert not any(key.startswith(("encoding.", "hint.")) for key in model.state_dict())
    assert model.encode_observation(swarm_obs(model)).shape[-1] == model.obs_size


def _perturb(obs: Observation) -> Observation:
    """Garbage everywhere an agent must not look: inactive agents and invisible neighbour rows."""
    g = torch.Generator().manual_seed(1)
    noise = lambda t: torch.randn(t.shape, generator=g) * 3  # noqa: E731
    inactive = ~obs.active
    hidden_rows = ~obs.visible
    own = torch.where(inactive.unsqueeze(-1), noise(obs.own), obs.own)
    nbr = torch.where(hidden_rows.unsqueeze(-1), noise(obs.neighbours), obs.neighbours)
    dist = torch.where(hidden_rows, noise(obs.distance).abs(), obs.distance)
    out = Observation(own=own, neighbours=nbr, visible=obs.visible, distance=dist,
                      neighbour_index=obs.neighbour_index, active=obs.active, global_obs=obs.global_obs)
    if obs.messages is not None:
        out.messages = torch.where(hidden_rows.unsqueeze(-1), noise(obs.messages), obs.messages)
        out.own_message = torch.where(inactive.unsqueeze(-1), noise(obs.own_message), obs.own_message)
    return out


@pytest.mark.parametrize("name", list(MODELS))
def test_inactive_and_invisible_agents_do_not_change_outputs(name):
    model = _fresh(name)
    obs = swarm_obs(model, n_agents=4, delta_obs=1.5)  # n_max 6: two inactive slots, short range
    assert (~obs.visible & obs.active.unsqueeze(-1)).any()  # some active agents miss some neighbours
    with torch.no_grad():
        clean = model(obs)
        dirty = model(_perturb(obs))
    act = obs.active
    for a, b in zip(clean, dirty):
        if a is not None:
            torch.testing.assert_close(a[act], b[act])


@pytest.mark.parametrize("name", list(MODELS))
def test_single_drone_forward_matches_the_swarm_batch(name):
    """Flight runs one drone at a time (batch of one, received messages as copies)."""
    model = _fresh(name)
    obs = swarm_obs(model)
    with torch.no_grad():
        batched = model(obs)
        for i in range(2):
            single = model(obs.select((slice(1, 2), slice(i, i + 1))))
            for a, b in zip(batched, single):
                if a is not None:
                    torch.testing.assert_close(a[1, i], b[0, 0], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name", list(MODELS))
def test_save_load_gives_identical_outputs(name, tmp_path):
    model = _fresh(name, agent_id=(name == "mappo"))
    obs = swarm_obs(model)
    save_policy(tmp_path / "p.pt", model, name, {"delta_obs": 2.5, "accel_limit": 2.0, "n_max": N_MAX}, 2.0)
    policy = load_policy(tmp_path / "p.pt")
    with torch.no_grad():
        for a, b in zip(model(obs), policy.model(obs)):
            if a is not None:
                torch.testing.assert_close(a, b, atol=0, rtol=0)


@pytest.mark.parametrize("name", [n for n in MODELS if _fresh(n).auxiliary_parameters()])
def test_ce_gradient_reaches_ce_module_and_ppo_gradient_does_not(name):
    model = _fresh(name)
    obs = swarm_obs(model)
    aux_params = set(model.auxiliary_parameters())
    mean, message, h, estimate = model(obs)
    mean.square().sum().backward()  # stands in for the PPO loss: it acts through the action mean only
    for p in aux_params:
        assert p.grad is None or torch.all(p.grad == 0), f"PPO gradient leaked into {name}'s CE module"
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for n, p in model.named_parameters() if p not in aux_params)
    model.zero_grad(set_to_none=True)
    model.auxiliary_loss(model(obs)[3], obs).backward()
    key_bias = {p for n, p in model.named_parameters() if n == "attention.w_k.bias"}  # the softmax cancels it
    for p in aux_params - key_bias:
        assert p.grad is not None and p.grad.abs().sum() > 0


def test_consmac_ce_module_is_every_ce_part():
    model = _fresh("consmac")
    names = {n.split(".")[0] for n, p in model.named_parameters() if p in set(model.auxiliary_parameters())}
    assert names == {"distance_encoder", "memory_updater", "attention", "global_estimator"}


def test_consensus_loss_is_kl_to_softmax_of_global_observation():
    model = _fresh("consmac")
    obs = swarm_obs(model)
    exact = torch.log_softmax(obs.global_obs.flatten(1), -1).unsqueeze(1).expand(-1, N_MAX, -1)
    assert float(consensus_loss(exact, obs)) == pytest.approx(0.0, abs=1e-6)
    uniform = torch.full_like(exact, -torch.log(torch.tensor(N_MAX * 4.0)))
    assert float(consensus_loss(uniform, obs)) > 0.1


def test_unknown_model_name():
    with pytest.raises(ValueError, match="unknown model"):
        build_model("qmix", 4)


def test_float16_policy_file_loads_close(tmp_path):
    model = _fresh("consmac")
    obs = swarm_obs(model)
    save_policy(tmp_path / "p16.pt", model, "consmac", {"delta_obs": 2.5, "accel_limit": 2.0, "n_max": N_MAX}, 2.0,
                half=True)
    policy = load_policy(tmp_path / "p16.pt")
    with torch.no_grad():
        torch.testing.assert_close(model(obs)[0], policy.model(obs)[0], atol=2e-3, rtol=1e-2)


@pytest.mark.parametrize("extra", [{}, {"relay_rank": True}, {"relay_map": True, "match_hint": True}],
                         ids=["plain", "relay_rank", "relay_map_match_hint"])
@pytest.mark.parametrize("name", list(MODELS))
def test_precomputed_inputs_give_the_same_outputs(name, extra):
    """The PPO update precomputes the weight-free inputs of a whole batch once (``precompute``) and
    slices minibatches off it (``Observation.rows``); the forward must not see the difference."""
    model = _fresh(name, **extra)
    obs = swarm_obs(model, num_envs=4, delta_obs=1.5)
    pre = model.precompute(obs)
    assert pre.derived is not None and "features" in pre.derived
    rows = torch.tensor([3, 1])
    with torch.no_grad():
        for whole, part in ((model(obs), model(pre)), (model(obs.rows(rows)), model(pre.rows(rows)))):
            for a, b in zip(whole, part):
                assert (a is None) == (b is None)
                if a is not None:
                    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_swarm_attention_equals_the_per_receiver_attention():
    """ConsMAC attends over whole swarms with batched matmuls in training (``_attend_swarms``); the
    per-receiver form over each agent's K neighbour tokens must give the same ``h``, gradients too."""
    import consdecaf.models.consmac as consmac

    model = _fresh("consmac")
    obs = swarm_obs(model, n_agents=5, num_envs=3, delta_obs=1.5)
    assert consmac.whole_swarms(obs) and (~obs.visible & obs.active.unsqueeze(-1)).any()
    outputs = []
    for swarm_path in (True, False):
        model.zero_grad()
        mem = torch.randn(3, N_MAX, model.learned_size, generator=torch.Generator().manual_seed(2))
        original = consmac.whole_swarms
        consmac.whole_swarms = lambda o: swarm_path  # noqa: E731
        try:
            h = model._attend(obs, mem)
        finally:
            consmac.whole_swarms = original
        (h * torch.arange(h.numel()).view_as(h).sin()).sum().backward()
        params = [*model.attention.parameters(), *model.distance_encoder.parameters()]
        outputs.append((h.detach(), [torch.zeros_like(p) if p.grad is None else p.grad.clone() for p in params]))
    (h1, g1), (h2, g2) = outputs
    active = obs.active.flatten()
    torch.testing.assert_close(h1[active], h2[active], atol=1e-5, rtol=1e-5)
    for a, b in zip(g1, g2):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("name", list(MODELS))
def test_the_rollout_and_update_outputs_are_the_forward_outputs(name):
    """``act`` (what the rollout and evaluation read) and ``train_outputs`` (what the update's losses
    read) give ``forward``'s numbers, on a swarm batch, its precomputed minibatch and one drone."""
    model = _fresh(name, relay_map=True, match_hint=True)
    obs = swarm_obs(model, num_envs=4, delta_obs=1.5)
    pre = model.precompute(obs).rows(torch.tensor([3, 1]))
    one = obs.select((slice(2, 3), slice(1, 2)))
    with torch.no_grad():
        for what, o, index in (("swarm", obs, None), ("minibatch", pre, None), ("one drone", one, torch.tensor([[1]]))):
            mean, message, _, estimate = model(o, index)
            for got, want, part in ((model.act(o, index), (mean, message), "act"),
                                    (model.train_outputs(o) if index is None else None, (mean, estimate), "train")):
                for a, b in zip(got or want, want):
                    assert (a is None) == (b is None), f"{what} {part}"
                    if a is not None:
                        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5, msg=lambda m: f"{what} {part}: {m}")
