"""GAE, the clipped objectives, value normalisation and the config against hand-computed cases."""

import pytest
import torch

from training import mappo
from training.config import ConfigError, TrainConfig, config_from_dict


def test_gae_hand_computed():
    # T = 3, one env, episode ends after the last step; gamma 0.8, lambda 0.95
    rewards = torch.tensor([[1.0], [2.0], [3.0]])
    values = torch.tensor([[0.5], [1.0], [1.5]])
    dones = torch.tensor([[0.0], [0.0], [1.0]])
    adv, ret = mappo.gae(rewards, values, dones, torch.tensor([2.0]), gamma=0.8, lam=0.95)
    # δ2 = 3 - 1.5 = 1.5 (terminal: no bootstrap);  A2 = 1.5
    # δ1 = 2 + 0.8*1.5 - 1 = 2.2;                    A1 = 2.2 + 0.8*0.95*1.5 = 3.34
    # δ0 = 1 + 0.8*1.0 - 0.5 = 1.3;                  A0 = 1.3 + 0.76*3.34 = 3.8384
    torch.testing.assert_close(adv.squeeze(), torch.tensor([3.8384, 3.34, 1.5]))
    torch.testing.assert_close(ret, adv + values)


def test_gae_does_not_bootstrap_across_an_episode_end():
    rewards = torch.tensor([[1.0], [1.0]])
    values = torch.tensor([[0.0], [10.0]])
    dones = torch.tensor([[1.0], [0.0]])
    adv, _ = mappo.gae(rewards, values, dones, torch.tensor([4.0]), gamma=0.5, lam=1.0)
    # step 0 ends an episode: A0 = 1 - 0 = 1; step 1 bootstraps from last_value: 1 + 0.5*4 - 10 = -7
    torch.testing.assert_close(adv.squeeze(), torch.tensor([1.0, -7.0]))


def test_clipped_surrogate_hand_computed():
    ratio = torch.tensor([1.5, 0.5, 0.5, 1.5, 1.1])
    adv = torch.tensor([2.0, 2.0, -1.0, -1.0, 1.0])
    loss = mappo.clipped_surrogate(ratio, adv, clip=0.2)
    # -min(r A, clip(r, 0.8, 1.2) A)
    torch.testing.assert_close(loss, torch.tensor([-2.4, -1.0, 0.8, 1.5, -1.1]))


def test_clipped_value_loss_hand_computed():
    loss = mappo.clipped_value_loss(torch.tensor([2.0, 1.1]), torch.tensor([1.0, 1.0]), torch.tensor([3.0, 0.0]), clip=0.2)
    # (2-3)² = 1 vs (1.2-3)² = 3.24 → 3.24;  (1.1-0)² = 1.21 vs (1.1-0)² → 1.21
    torch.testing.assert_close(loss, torch.tensor([3.24, 1.21]))


def test_value_norm_round_trip_and_statistics():
    norm = mappo.ValueNorm(beta=0.9)
    x = torch.tensor([1.0, 3.0, 5.0])
    for _ in range(200):
        norm.update(x)
    mean, std = norm.stats()
    assert float(mean) == pytest.approx(3.0, rel=1e-4)
    assert float(std) == pytest.approx(x.std(unbiased=False).item(), rel=1e-3)
    torch.testing.assert_close(norm.denormalize(norm.normalize(x)), x)


def test_masked_mean_ignores_inactive_slots():
    x = torch.tensor([[1.0, 2.0, 100.0]])
    active = torch.tensor([[True, True, False]])
    assert float(mappo.masked_mean(x, active)) == pytest.approx(1.5)


def test_update_ignores_inactive_agent_slots():
    """Garbage in inactive slots' actions and log-probs must not change the update."""
    from consdecaf.models import Critic, build_model
    from training.env import FormationEnv
    from training.rollout import collect

    cfg = TrainConfig(algo="consmac", num_envs=2, epochs=1, minibatches=1,
                      model=dict(hidden=8, message_size=8, distance_code=4, heads=2),
                      env=dict(n_max=4, agents=(3, 3), episode_length=4))

    def run(garbage):
        torch.manual_seed(0)
        env = FormationEnv(cfg.env, num_envs=2, seed=0)
        model, critic = build_model("consmac", 4, cfg.model), Critic(env.state_size, 8)
        opt = torch.optim.SGD(list(model.parameters()) + list(critic.parameters()), lr=0.1)
        steps, _ = collect(env, model, critic, torch.tensor(0.5), 1.0, 0.02)
        if garbage:
            inactive = ~steps["active"]
            steps["actions"][inactive] = 7.0
            steps["logprobs"][inactive] = -50.0
        mappo.update(model, critic, opt, steps, cfg, lambda: torch.tensor(0.5), mappo.ValueNorm(), torch.Generator().manual_seed(0))
        return torch.cat([p.detach().flatten() for p in model.parameters()])

    torch.testing.assert_close(run(False), run(True))


def test_config_rejects_unknown_fields_and_wrong_types():
    with pytest.raises(ConfigError, match="unknown config field 'learning_rate'"):
        config_from_dict({"learning_rate": 1e-3})
    with pytest.raises(ConfigError, match=r"unknown config field \[env\] 'gravity'"):
        config_from_dict({"env": {"gravity": 9.8}})
    with pytest.raises(ConfigError, match="num_envs must be int"):
        config_from_dict({"num_envs": "many"})
    with pytest.raises(ConfigError, match="delta_obs must be float"):
        config_from_dict({"env": {"delta_obs": [2]}})
    with pytest.raises(ConfigError, match="unknown algo"):
        config_from_dict({"algo": "qmix"})
    cfg = config_from_dict({"algo": "mappo", "env": {"agents": 7}, "model": {"hidden": 32}})
    assert cfg.env.agents == (7, 7) and cfg.model.hidden == 32
    assert config_from_dict(cfg.to_dict()) == cfg


def test_gae_per_agent_rewards_equal_one_gae_per_agent():
    gen = torch.Generator().manual_seed(0)
    rewards, values = torch.randn(5, 2, 3, generator=gen), torch.randn(5, 2, 3, generator=gen)
    dones = torch.zeros(5, 2)
    dones[2, 0] = 1.0
    last = torch.randn(2, 3, generator=gen)
    adv, ret = mappo.gae(rewards, values, dones, last, gamma=0.8, lam=0.95)
    for a in range(3):
        one, _ = mappo.gae(rewards[..., a], values[..., a], dones, last[:, a], gamma=0.8, lam=0.95)
        torch.testing.assert_close(adv[..., a], one)


def test_per_agent_critic_trains_and_ignores_inactive_slots():
    """With local_reward the critic gives one value per slot; garbage in inactive slots' values,
    rewards and log-probs must not change the update."""
    from consdecaf.models import Critic, build_model
    from training.env import FormationEnv
    from training.rollout import collect

    cfg = TrainConfig(algo="mappo", num_envs=2, epochs=1, minibatches=1, model=dict(hidden=8),
                      env=dict(n_max=4, agents=(3, 3), episode_length=4, local_reward=5.0))

    def run(garbage):
        torch.manual_seed(0)
        env = FormationEnv(cfg.env, num_envs=2, seed=0)
        model, critic = build_model("mappo", 4, cfg.model), Critic(env.state_size, 8, agents=4)
        opt = torch.optim.SGD(list(model.parameters()) + list(critic.parameters()), lr=0.1)
        steps, _ = collect(env, model, critic, torch.tensor(0.5), 1.0, 0.02)
        assert steps["values"].shape == (4, 2, 4) and steps["rewards"].shape == (4, 2, 4)
        if garbage:
            inactive = ~steps["active"]
            steps["logprobs"][inactive] = -50.0
            steps["values"][inactive] = 9.0
            steps["rewards"][inactive] = 9.0
        norm = mappo.ValueNorm()
        mappo.update(model, critic, opt, steps, cfg, lambda: torch.tensor(0.5), norm, torch.Generator().manual_seed(0))
        return torch.cat([p.detach().flatten() for p in [*model.parameters(), *critic.parameters()]])

    torch.testing.assert_close(run(False), run(True))


def test_ce_epochs_fixes_the_ce_module_after_its_epochs_and_keeps_the_policy_inputs():
    """``ce_epochs=1`` of 2: the CE parameters end where one epoch leaves them (the same first
    epoch), the policy keeps training in the second, and the frozen ``h`` gives the same actions."""
    from consdecaf.models import Critic, build_model
    from training.env import FormationEnv
    from training.rollout import OBS_FIELDS, collect, observation_from

    base = dict(algo="consmac", num_envs=2, minibatches=2, lr=1e-2,
                model=dict(hidden=8, message_size=8, distance_code=4, heads=2),
                env=dict(n_max=4, agents=(3, 3), episode_length=4))

    def run(epochs, ce_epochs):
        cfg = TrainConfig(**base, epochs=epochs, ce_epochs=ce_epochs)
        torch.manual_seed(0)
        env = FormationEnv(cfg.env, num_envs=2, seed=0)
        model, critic = build_model("consmac", 4, cfg.model), Critic(env.state_size, 8)
        opt = torch.optim.Adam([*model.parameters(), *critic.parameters()], lr=cfg.lr)
        steps, _ = collect(env, model, critic, torch.tensor(0.5), 1.0, 0.02)
        log = mappo.update(model, critic, opt, steps, cfg, lambda: torch.tensor(0.5), mappo.ValueNorm(),
                           torch.Generator().manual_seed(0))
        flat = lambda ps: torch.cat([p.detach().flatten() for p in ps])  # noqa: E731
        pe = [p for n, p in model.named_parameters() if n.split(".")[0] in ("observation_encoder", "weight_encoder", "executor")]
        return flat(model.auxiliary_parameters()), flat(pe), log, model, steps

    ce_one, pe_one, _, _, _ = run(1, 0)
    ce_frozen, pe_frozen, log, model, steps = run(2, 1)
    ce_all, _, _, _, _ = run(2, 0)
    torch.testing.assert_close(ce_frozen, ce_one)
    assert not torch.allclose(pe_frozen, pe_one)
    assert not torch.allclose(ce_all, ce_one)
    assert log["aux_loss"] > 0  # averaged over the minibatches that computed it

    obs = model.precompute(observation_from({k: steps[k].flatten(0, 1) for k in OBS_FIELDS if k in steps},
                                            model.message_size))
    with torch.no_grad():
        mean, message, h, estimate = model(obs)
        mean_f, message_f, h_f, estimate_f = model(model.freeze_auxiliary(obs))
    torch.testing.assert_close(mean_f, mean)
    torch.testing.assert_close(message_f, message)
    assert estimate is not None and estimate_f is None


def test_config_rejects_ce_epochs_outside_the_epochs():
    with pytest.raises(ConfigError, match="ce_epochs must be an integer from 0"):
        TrainConfig(epochs=3, ce_epochs=4)
    with pytest.raises(ConfigError, match="ce_epochs must be an integer from 0"):
        TrainConfig(ce_epochs=-1)



@pytest.mark.parametrize("extra", [{}, {"relay_map": True, "match_hint": True}], ids=["plain", "relay_map_match_hint"])
@pytest.mark.parametrize("name", ["mappo", "mappo_relay", "consmac", "tarmac", "masia"])
def test_the_rollout_keeps_the_inputs_the_update_would_compute(name, extra):
    """``collect`` keeps what the model derived from each observation alone; the update's batch
    built from it (``stored_observation``, no gathered message copies) must give the same inputs
    as the batch rebuilt from the stored fields and precomputed afresh, and the same outputs."""
    from consdecaf.models import Critic, ModelConfig, build_model
    from training.env import FormationEnv
    from training.rollout import OBS_FIELDS, collect, observation_from, stored_observation

    torch.manual_seed(0)
    model = build_model(name, 5, ModelConfig(hidden=8, message_size=8, distance_code=4, heads=2, **extra))
    env = FormationEnv(num_envs=3, seed=0, n_max=5, agents=(4, 4), episode_length=4, delta_obs=1.5)
    steps, _ = collect(env, model, Critic(env.state_size, 8), torch.tensor(0.5), 1.0, 0.02)
    assert "derived.features" in steps
    kept = model.precompute(stored_observation(steps, model.message_size))
    fresh = model.precompute(observation_from({k: steps[k].flatten(0, 1) for k in (*OBS_FIELDS, "own_point")
                                               if k in steps}, model.message_size))
    assert kept.messages is None and set(kept.derived) == set(fresh.derived)
    for key in fresh.derived:
        torch.testing.assert_close(kept.derived[key], fresh.derived[key], atol=0, rtol=0)
    with torch.no_grad():
        for a, b in zip(model(kept), model(fresh)):
            if a is not None:
                torch.testing.assert_close(a, b, atol=0, rtol=0)
