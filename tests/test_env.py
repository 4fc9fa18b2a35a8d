import math

import pytest
import torch

from consdecaf.formations import formation
from consdecaf.metrics import hausdorff
from training.env import EnvConfig, FormationEnv


def test_one_step_by_hand_and_clipping():
    env = FormationEnv(num_envs=1, seed=0, agents=5, drag=0.5, speed_limit=10.0)
    env.reset()
    p0, v0 = env.state.pos.clone(), env.state.vel.clone()
    action = torch.zeros(1, 8, 2)
    action[0, 0] = torch.tensor([0.2, 3.0])  # y is clipped to accel_limit 0.5
    action[0, 6] = torch.tensor([1.0, 1.0])  # slot 6 is inactive: ignored
    env.step(action)
    c = env.config
    accel = torch.tensor([0.2, 0.5])
    v_expected = v0[0, 0] * (1 - c.drag * c.dt) + accel * c.dt
    assert torch.allclose(env.state.vel[0, 0], v_expected)
    assert torch.allclose(env.state.pos[0, 0], p0[0, 0] + v_expected * c.dt)
    assert torch.all(env.state.pos[0, 5:] == 0) and torch.all(env.state.vel[0, 5:] == 0)


def test_accel_lag_is_a_first_order_lag_on_the_applied_acceleration():
    """A constant command: the applied acceleration approaches it as 1 - exp(-t/tau), the velocity
    integrates that, and a dropped agent keeps nothing of it."""
    tau, u = 0.15, 0.5
    env = FormationEnv(num_envs=1, seed=0, agents=5, accel_lag=tau, speed_limit=10.0)
    env.reset()
    v0 = env.state.vel[0, 0].clone()
    command = torch.zeros(1, 8, 2)
    command[0, :5, 0] = u
    applied = []
    for _ in range(5):
        env.step(command)
        applied.append(float(env.state.acc[0, 0, 0]))
    expected = [u * (1 - math.exp(-(k + 1) * 0.1 / tau)) for k in range(5)]
    assert applied == pytest.approx(expected, rel=1e-5)
    assert float(env.state.vel[0, 0, 0] - v0[0]) == pytest.approx(sum(expected) * 0.1, rel=1e-5)
    drop = torch.zeros(1, 8, dtype=torch.bool)
    drop[0, 1] = True
    env.deactivate(drop)
    assert torch.all(env.state.acc[0, 1] == 0)
    # without the lag the command is applied at once (the paper's double integrator)
    plain = FormationEnv(num_envs=1, seed=0, agents=5, speed_limit=10.0)
    plain.reset()
    plain.step(command)
    assert float(plain.state.acc[0, 0, 0]) == pytest.approx(u)


def test_speed_limit():
    env = FormationEnv(num_envs=1, seed=0, agents=5, speed_limit=0.3, accel_limit=100.0)
    env.reset()
    for _ in range(3):
        env.step(torch.full((1, 8, 2), 100.0))
    assert env.state.vel[0, :5].norm(dim=-1).max().item() == pytest.approx(0.3, rel=1e-5)


def test_reward_terms_match_equations_on_a_hand_made_state():
    env = FormationEnv(num_envs=1, seed=0, agents=5, delta_safe=0.4, spacing=1.0)
    shape = formation(5)
    pos = shape + torch.tensor([0.0, 3.0])
    pos[1] = pos[0] + torch.tensor([0.1, 0.0])  # agent 1 now collides with agent 0
    full = torch.zeros(1, 8, 2)
    full[0, :5] = pos
    env.reset(positions=full)
    c = env.config
    prev_rf, prev_rv = 0.0, 0.0
    for step in range(3):
        before = env.state.pos.clone()
        _, reward, _, info = env.step(torch.zeros(1, 8, 2))
        p = env.state.pos[0, :5]
        assert torch.allclose(p, before[0, :5])  # at rest, zero action: nothing moves
        centroid = p.mean(0)
        d_hd = hausdorff(p - centroid, shape).item()
        d_nav = (centroid - torch.tensor(c.destination)).norm().item()
        r_f = -d_hd - c.omega_1 * prev_rf  # eq. (1)
        r_v = -d_nav - c.omega_2 * prev_rv  # eq. (2)
        r_c = 2  # eq. (3): the pair (0, 1) counted in both orders
        expected = c.omega_f * r_f + c.omega_v * r_v - c.omega_c * r_c  # eq. (4)
        assert reward.item() == pytest.approx(expected, rel=1e-5)
        assert info["collisions"].item() == 2 and info["hd"].item() == pytest.approx(d_hd, rel=1e-5)
        prev_rf, prev_rv = r_f, r_v


def test_inactive_agents_never_count():
    env = FormationEnv(num_envs=1, seed=0, agents=5)
    pos = torch.zeros(1, 8, 2)
    pos[0, :5] = formation(5) + torch.tensor([0.0, 10.0])  # formed, at the destination
    env.reset(positions=pos)
    env.state.pos[0, 6] = env.state.pos[0, 0]  # garbage in an inactive slot right on top of agent 0
    _, _, _, info = env.step(torch.zeros(1, 8, 2))
    assert info["collisions"].item() == 0
    assert info["hd"].item() == pytest.approx(0.0, abs=1e-5)
    assert bool(info["formed"][0])
    assert not env.obs.visible[0, 6].any() and torch.all(env.obs.flat()[0, 6] == 0)
    assert not (env.obs.neighbour_index[0] == 6).any()


def test_ptp_metric():
    env = FormationEnv(num_envs=1, seed=0, agents=5, metric="ptp")
    pos = torch.zeros(1, 8, 2)
    shape = formation(5)
    pos[0, :5] = shape[[1, 0, 2, 3, 4]]  # HD 0, but slots 0 and 1 swapped for PTP
    env.reset(positions=pos)
    _, _, _, info = env.step(torch.zeros(1, 8, 2))
    assert info["hd"].item() == pytest.approx(0.0, abs=1e-5)
    assert info["metric"].item() == pytest.approx((shape[0] - shape[1]).norm().item(), rel=1e-5)


def test_seeding_reproduces():
    def rollout(seed):
        env = FormationEnv(num_envs=4, seed=seed, dropout_interval=7)
        env.reset()
        gen = torch.Generator().manual_seed(0)
        rewards = []
        for _ in range(120):  # crosses an auto-reset
            _, r, _, _ = env.step(torch.rand(4, 8, 2, generator=gen) - 0.5)
            rewards.append(r)
        return torch.stack(rewards), env.state.pos.clone()

    r1, p1 = rollout(3)
    r2, p2 = rollout(3)
    r3, _ = rollout(4)
    assert torch.equal(r1, r2) and torch.equal(p1, p2)
    assert not torch.equal(r1, r3)


def test_dropout_schedule_floor_and_auto_reset():
    env = FormationEnv(num_envs=32, seed=1, agents=8, dropout_interval=10, dropout_floor=5)
    env.reset()
    counts = []
    for t in range(1, 101):
        before = env.state.active.sum(-1)
        _, _, done, info = env.step(torch.zeros(32, 8, 2))
        n = info["n_active"]
        if t % 10 == 0:
            assert torch.all(n == torch.clamp(before - 1, min=5))  # exactly one per interval
        else:
            assert torch.equal(n, before)
        counts.append(n)
    assert min(int(c.min()) for c in counts) == 5
    assert bool(done.all())
    assert torch.all(env.state.active.sum(-1) == 8)  # auto-reset restored the swarm
    assert torch.all(env.state.t == 0)


def test_final_info_and_success():
    env = FormationEnv(num_envs=2, seed=0, agents=5, episode_length=3)
    pos = torch.zeros(2, 8, 2)
    pos[0, :5] = formation(5) + torch.tensor([0.0, 10.0])
    pos[1, :5] = formation(5)
    env.reset(positions=pos)
    for _ in range(3):
        _, _, done, info = env.step(torch.zeros(2, 8, 2))
    assert done.all()
    assert info["final"]["success"].tolist() == [True, False]
    assert info["final"]["formed_at"].tolist() == [1, 1]


@pytest.mark.parametrize("kwargs, word", [
    (dict(agents=9), "n_max"), (dict(delta_obs=-1.0), "delta_obs"), (dict(metric="l2"), "metric"),
    (dict(agents=1), "agents"), (dict(delta_safe=4.0), "delta_safe"), (dict(dt=float("nan")), "dt"),
    (dict(accel_lag=-0.1), "accel_lag"),
])
def test_bad_config(kwargs, word):
    with pytest.raises(ValueError, match=word):
        EnvConfig(**kwargs)


def test_nan_actions_and_bad_shapes():
    env = FormationEnv(num_envs=2, seed=0)
    env.reset()
    bad = torch.zeros(2, 8, 2)
    bad[1, 3, 0] = math.nan
    with pytest.raises(ValueError, match="NaN"):
        env.step(bad)
    with pytest.raises(ValueError, match="shape"):
        env.step(torch.zeros(2, 5, 2))
    with pytest.raises(ValueError, match="n_agents"):
        env.reset(n_agents=9)


def test_messages_reach_next_observation_and_reset_clears_them():
    env = FormationEnv(num_envs=2, seed=0, agents=8, episode_length=2, delta_obs=100.0, delta_safe=0.1)
    env.reset()
    msgs = torch.randn(2, 8, 3)
    obs, _, _, _ = env.step(torch.zeros(2, 8, 2), messages=msgs)
    assert torch.equal(obs.own_message, msgs)
    j = obs.neighbour_index[0, 0, 0]
    assert torch.equal(obs.messages[0, 0, 0], msgs[0, j])
    obs, _, done, _ = env.step(torch.zeros(2, 8, 2), messages=msgs)
    assert done.all() and torch.all(obs.own_message == 0)


def test_pettingzoo_api():
    from pettingzoo.test import parallel_api_test

    from training.pettingzoo_env import FormationParallelEnv

    parallel_api_test(FormationParallelEnv(5), num_cycles=150)
    parallel_api_test(FormationParallelEnv(8, dropout_interval=10), num_cycles=150)


@pytest.mark.slow
def test_compiled_step_equals_eager():
    outs = []
    for compile in (False, True):
        env = FormationEnv(num_envs=8, seed=5, compile=compile, dropout_interval=5)
        env.reset()
        gen = torch.Generator().manual_seed(0)
        rewards = [env.step(torch.rand(8, 8, 2, generator=gen) - 0.5)[1] for _ in range(30)]
        outs.append((torch.stack(rewards), env.obs.flat()))
    assert torch.allclose(outs[0][0], outs[1][0], atol=1e-4)
    assert torch.allclose(outs[0][1], outs[1][1], atol=1e-5)


def test_local_reward_charges_each_agent_its_own_distance_to_the_nearest_point():
    pos = torch.zeros(1, 8, 2)
    shape = formation(5)
    pos[0, :5] = shape
    pos[0, 1, 0] += 0.3  # one agent off its point (the centroid moves by 0.06 m)
    env = FormationEnv(num_envs=1, seed=0, agents=5, local_reward=5.0)
    env.reset(positions=pos)
    _, reward, _, info = env.step(torch.zeros(1, 8, 2))
    rel = pos[0, :5] - pos[0, :5].mean(0)
    nearest = (rel.unsqueeze(1) - shape.unsqueeze(0)).norm(dim=-1).min(-1).values
    torch.testing.assert_close(info["agent_reward"][0, :5], reward[0] - 5.0 * nearest)
    assert torch.all(info["agent_reward"][0, 5:] == 0)  # inactive slots
    assert nearest[1] > nearest[[0, 2, 3, 4]].max()  # the displaced agent pays most
    plain = FormationEnv(num_envs=1, seed=0, agents=5)
    plain.reset(positions=pos)
    _, plain_reward, _, plain_info = plain.step(torch.zeros(1, 8, 2))
    assert "agent_reward" not in plain_info and torch.equal(plain_reward, reward)  # shared reward unchanged
    with pytest.raises(ValueError, match="local_reward"):
        EnvConfig(local_reward=-1.0)


def test_local_collision_charges_only_the_agents_in_contact():
    pos = torch.zeros(1, 8, 2)
    pos[0, :5] = formation(5) * 3.0  # spread: no pair within delta_safe ...
    pos[0, 1] = pos[0, 0] + torch.tensor([0.2, 0.0])  # ... except agents 0 and 1 (0.2 m < 0.3 m)
    env = FormationEnv(num_envs=1, seed=0, agents=5, local_collision=2.0)
    assert env.per_agent_reward
    env.reset(positions=pos)
    _, reward, _, info = env.step(torch.zeros(1, 8, 2))
    assert float(info["collisions"][0]) == 2.0  # eq. (3): one pair, counted once per direction
    expected = reward[0] - 2.0 * torch.tensor([1.0, 1.0, 0.0, 0.0, 0.0])
    torch.testing.assert_close(info["agent_reward"][0, :5], expected)
    assert torch.all(info["agent_reward"][0, 5:] == 0)
    both = FormationEnv(num_envs=1, seed=0, agents=5, local_collision=2.0, local_reward=5.0)
    both.reset(positions=pos)
    _, _, _, both_info = both.step(torch.zeros(1, 8, 2))
    only_hd = FormationEnv(num_envs=1, seed=0, agents=5, local_reward=5.0)
    only_hd.reset(positions=pos)
    _, _, _, hd_info = only_hd.step(torch.zeros(1, 8, 2))
    torch.testing.assert_close(both_info["agent_reward"], hd_info["agent_reward"] - 2.0 * torch.tensor(
        [[1.0, 1.0, 0, 0, 0, 0, 0, 0]]))
    with pytest.raises(ValueError, match="local_collision"):
        EnvConfig(local_collision=-0.5)


def test_proximity_radius_ramps_the_own_charge_before_contact():
    pos = torch.zeros(1, 8, 2)
    pos[0, :5] = formation(5) * 3.0  # spread: no pair within 0.6 m ...
    pos[0, 1] = pos[0, 0] + torch.tensor([0.45, 0.0])  # ... except agents 0 and 1: half-way down the ramp
    pos[0, 3] = pos[0, 2] + torch.tensor([0.1, 0.0])  # and agents 2 and 3: in contact, a full charge
    env = FormationEnv(num_envs=1, seed=0, agents=5, local_collision=2.0, proximity_radius=0.6)
    env.reset(positions=pos)
    _, reward, _, info = env.step(torch.zeros(1, 8, 2))
    assert float(info["collisions"][0]) == 2.0  # eq. (3) still counts contacts only
    expected = reward[0] - 2.0 * torch.tensor([0.5, 0.5, 1.0, 1.0, 0.0])
    torch.testing.assert_close(info["agent_reward"][0, :5], expected, atol=1e-5, rtol=0)
    for bad in (0.2, 0.3, 5.0, float("nan")):  # below or at delta_safe, beyond delta_obs, not a number
        with pytest.raises(ValueError, match="proximity_radius"):
            EnvConfig(local_collision=2.0, proximity_radius=bad)
    with pytest.raises(ValueError, match="local_collision"):  # a ramp with no charge to shape does nothing
        EnvConfig(proximity_radius=0.6)


def test_local_reward_under_ptp_is_the_distance_to_the_own_slot():
    pos = torch.zeros(1, 8, 2)
    shape = formation(5)
    pos[0, :5] = shape[[1, 0, 2, 3, 4]]  # the shape exactly, agents 0 and 1 in each other's slots
    hd_env = FormationEnv(num_envs=1, seed=0, agents=5, local_reward=5.0)
    hd_env.reset(positions=pos)
    _, hd_reward, _, hd_info = hd_env.step(torch.zeros(1, 8, 2))
    torch.testing.assert_close(hd_info["agent_reward"][0, :5], hd_reward[0].expand(5), atol=1e-4, rtol=0)
    env = FormationEnv(num_envs=1, seed=0, agents=5, local_reward=5.0, metric="ptp")
    env.reset(positions=pos)
    _, reward, _, info = env.step(torch.zeros(1, 8, 2))
    swap = (shape[0] - shape[1]).norm()
    own = torch.tensor([swap, swap, 0.0, 0.0, 0.0])
    torch.testing.assert_close(info["agent_reward"][0, :5], reward[0] - 5.0 * own, atol=1e-4, rtol=0)


def test_spawn_dropout_starts_from_the_bigger_formation_minus_one():
    env = FormationEnv(num_envs=64, seed=0, agents=7, spawn_dropout=1.0)
    env.reset()
    s = env.state
    assert torch.all(s.active.sum(-1) == 7)
    assert torch.all(s.vel == 0)
    shape8 = formation(8)
    holes = (~s.active).float().argmax(-1)  # the removed slot, the only inactive one of 8
    for b in range(64):
        keep = torch.arange(8) != holes[b]
        offset = s.pos[b, keep] - shape8[keep]  # one translation plus a jitter of at most 0.05 m
        assert (offset - offset.mean(0)).abs().max() <= 0.1
    assert len(set(holes.tolist())) > 4  # the removed drone varies
    mixed = FormationEnv(num_envs=400, seed=0, agents=(5, 8), spawn_dropout=0.5)
    mixed.reset()
    holed = (mixed.state.active.long().cumsum(-1) - 1 != torch.arange(8)) & mixed.state.active
    share = holed.any(-1).float().mean()  # a hole before an active slot: a post-drop-out spawn
    assert 0.2 < share < 0.5  # half of the 5-7-agent episodes; never the 8-agent ones
    with pytest.raises(ValueError, match="spawn_dropout"):
        EnvConfig(spawn_dropout=1.5)


def test_evaluation_ignores_spawn_dropout():
    from consdecaf.models import build_model
    from training.evaluate import evaluate
    model = build_model("mappo", 8)
    a = evaluate(model, EnvConfig(agents=5, episode_length=5), 1.0, episodes=4, seed=1)
    b = evaluate(model, EnvConfig(agents=5, episode_length=5, spawn_dropout=1.0), 1.0, episodes=4, seed=1)
    assert a == b


def test_for_swarm_keeps_small_swarms_and_grows_room_and_time_beyond_eight():
    from training.env import SCALE_FROM, swarm_scale
    from consdecaf.formations import formation_radius

    base = EnvConfig(n_max=64, agents=(5, 8), spawn_half_width=2.0, episode_length=200, speed_limit=2.0)
    for n in (2, 5, SCALE_FROM):  # unchanged up to 8 drones, but for the agent count
        small = base.for_swarm(n)
        assert small.agents == (n, n) and (small.spawn_half_width, small.episode_length) == (2.0, 200)
    big = base.for_swarm(32)
    assert big.spawn_half_width == pytest.approx(4.0)  # 32 drones in 64 m^2: 8 drones' density in 16 m^2
    farther = 2.0 * math.sqrt(2.0) + formation_radius(32) - formation_radius(8)
    assert big.episode_length == 200 + math.ceil(2 * farther / 2.0 / 0.1 - 1e-9)
    assert swarm_scale(base, 32) == (pytest.approx(4.0), pytest.approx(2 * farther / 2.0))
    # a shape that grows faster needs more time; n_max grows to hold the swarm
    assert EnvConfig(shape="line", n_max=8).for_swarm(32).episode_length > EnvConfig(shape="grid", n_max=8).for_swarm(32).episode_length
    assert EnvConfig(n_max=8).for_swarm(20).n_max == 20


@pytest.mark.parametrize("shape", ["grid", "wedge"])
def test_env_scores_the_configured_shape(shape):
    env = FormationEnv(EnvConfig(n_max=20, agents=(20, 20), shape=shape), num_envs=2, seed=0)
    target = formation(20, shape=shape)
    env.reset(positions=(target + torch.tensor([3.0, 4.0])).expand(2, 20, 2))
    metric, hd, _, _ = env.formation_metrics()
    assert torch.all(hd < 1e-5)
    env.reset(positions=(formation(20) + torch.tensor([3.0, 4.0])).expand(2, 20, 2))  # the ring is not it
    assert torch.all(env.formation_metrics()[1] > 0.5)
