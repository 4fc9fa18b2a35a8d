"""The match hint: each drone's own formation point from the min-sum matching of what it sees."""

import itertools

import pytest
import torch

from consdecaf.formations import formation
from consdecaf.metrics import _pairwise, min_sum_assignment
from consdecaf.models import ModelConfig, build_model
from consdecaf.observation import build_observation, local_observation

DEST = torch.tensor([0.0, 10.0])


def _brute_force(cost, rows, cols):
    """Minimum total cost over every way to pair the real rows with the real columns."""
    r, c = rows.nonzero().squeeze(-1).tolist(), cols.nonzero().squeeze(-1).tolist()
    if len(r) > len(c):
        return min(sum(cost[i, j] for i, j in zip(sub, c)) for sub in itertools.permutations(r, len(c)))
    return min(sum(cost[i, j] for i, j in zip(r, sub)) for sub in itertools.permutations(c, len(r)))


def test_min_sum_assignment_is_optimal_under_masks_and_rectangular_shapes():
    gen = torch.Generator().manual_seed(0)
    cost = torch.rand(12, 6, 5, generator=gen) * 3
    rows = torch.rand(12, 6, generator=gen) > 0.3
    cols = torch.rand(12, 5, generator=gen) > 0.3
    rows[:, 0] = cols[:, 0] = True
    partner = min_sum_assignment(cost, rows, cols)
    for k in range(12):
        got = partner[k]
        assert torch.all(got[~rows[k]] == -1)
        used = got[got >= 0]
        assert len(set(used.tolist())) == len(used) == min(int(rows[k].sum()), int(cols[k].sum()))
        assert all(cols[k, j] for j in used.tolist())
        total = sum(float(cost[k, i, j]) for i, j in enumerate(got.tolist()) if j >= 0)
        assert total == pytest.approx(float(_brute_force(cost[k], rows[k], cols[k])), abs=1e-5)


def _points(model, obs):
    return obs.own[..., :2] - model.encode_observation(obs)[..., -4:-2] / 0.2  # own position - hint


def test_drones_that_see_each_other_pick_distinct_points_of_the_global_matching():
    gen = torch.Generator().manual_seed(1)
    model = build_model("mappo", 8, ModelConfig(hidden=16, match_hint=True))
    pos = torch.rand(32, 7, 2, generator=gen) * 4 - 2 + DEST
    obs = build_observation(pos, torch.zeros_like(pos), torch.ones(32, 7, dtype=torch.bool), DEST, 100.0, n_max=8)
    points = _points(model, obs)
    shape = formation(7)
    best = min_sum_assignment(_pairwise(pos - DEST, shape.expand(32, 7, 2)))
    torch.testing.assert_close(points, shape[best], atol=1e-4, rtol=0)
    # the same drone in flight, from what its link delivered, gets the same point
    one = local_observation(pos[3, 2], [0, 0], pos[3, [0, 1, 3, 4, 5, 6]], torch.zeros(6, 2), DEST, 100.0, 8)
    torch.testing.assert_close(_points(model, one)[0, 0], points[3, 2], atol=1e-4, rtol=0)


def test_the_matching_holds_while_drones_fly_straight_at_their_points_and_is_zero_when_formed():
    gen = torch.Generator().manual_seed(2)
    model = build_model("mappo", 8, ModelConfig(hidden=16, match_hint=True))
    pos = torch.rand(16, 6, 2, generator=gen) * 4 - 2 + DEST
    active = torch.ones(16, 6, dtype=torch.bool)

    def points_at(p):
        return _points(model, build_observation(p, torch.zeros_like(p), active, DEST, 100.0, n_max=8))

    start = points_at(pos)
    for share in (0.3, 0.7, 1.0):
        progress = torch.rand(16, 6, 1, generator=gen) * share  # each drone at its own pace
        now = pos + progress * (start + DEST - pos)
        torch.testing.assert_close(points_at(now), start, atol=1e-4, rtol=0)
    assert torch.allclose(points_at(start + DEST) - start, torch.zeros(16, 6, 2), atol=1e-5)


def test_a_drone_that_sees_part_of_the_swarm_matches_what_it_sees_and_inactive_slots_stay_zero():
    model = build_model("mappo", 8, ModelConfig(hidden=16, match_hint=True))
    # drone 0 sees only drone 1 (range 2 m): it matches the two of them to the 2-drone shape
    pos = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [5.0, 0.0], [9.0, 9.0]]]) + DEST
    active = torch.tensor([[True, True, True, False]])
    obs = build_observation(pos, torch.zeros_like(pos), active, DEST, 2.0, n_max=8)
    points = _points(model, obs)
    torch.testing.assert_close(points[0, 0], formation(2)[0] if formation(2)[0, 0] < 0 else formation(2)[1])
    assert torch.all(model.encode_observation(obs)[0, 3] == 0)


def test_a_stored_point_gives_the_same_input_as_solving_it_and_bad_configs_are_refused():
    from training.config import ConfigError, TrainConfig

    cfg = ModelConfig(hidden=16, message_size=8, distance_code=4, heads=2, relay_rank=True, match_hint=True)
    model = build_model("consmac", 8, cfg)
    gen = torch.Generator().manual_seed(3)
    pos = torch.rand(4, 8, 2, generator=gen) * 4 - 2 + DEST
    active = torch.ones(4, 8, dtype=torch.bool)
    active[:, 6:] = False
    obs = build_observation(pos, torch.zeros_like(pos), active, DEST, 3.0, n_max=8,
                            messages=torch.rand(4, 8, model.message_size, generator=gen) * 3)
    solved = model.encode_observation(obs)
    obs.own_point = model.own_point(obs)
    torch.testing.assert_close(model.encode_observation(obs), solved)
    with pytest.raises(ValueError, match="choose one"):
        build_model("mappo", 8, ModelConfig(slot_hint=True, match_hint=True))
    with pytest.raises(ConfigError, match="choose one"):
        TrainConfig(model=dict(slot_hint=True, match_hint=True))
    with pytest.raises(ConfigError, match="slot_spacing"):
        TrainConfig(model=dict(match_hint=True), env=dict(spacing=1.5))


def test_training_with_the_match_hint_stores_the_points_it_solved():
    from training.config import TrainConfig
    from training.env import FormationEnv
    from training.rollout import collect, observation_from
    from consdecaf.models.base import Critic

    cfg = TrainConfig(algo="mappo_relay", model=dict(hidden=16, match_hint=True), env=dict(agents=[5, 5]))
    env = FormationEnv(cfg.env, num_envs=3, seed=0)
    model = build_model(cfg.algo, env.n_max, cfg.model)
    critic = Critic(env.state_size, 16)
    steps, _ = collect(env, model, critic, torch.tensor(0.5), cfg.action_scale, cfg.reward_scale)
    assert steps["own_point"].shape == (cfg.env.episode_length, 3, env.n_max, 2)
    t = 7
    fields = {k: steps[k][t] for k in ("own", "neighbours", "visible", "distance", "neighbour_index",
                                       "active", "own_message", "global_obs")}
    obs = observation_from(fields, model.message_size)
    torch.testing.assert_close(model.own_point(obs), steps["own_point"][t])


def test_a_formed_swarm_off_the_destination_is_pointed_back_by_its_offset():
    gen = torch.Generator().manual_seed(4)
    shape = formation(6)
    pos = shape[torch.randperm(6, generator=gen)] + DEST + torch.tensor([1.5, -0.7])  # formed, off the destination
    obs = build_observation(pos.unsqueeze(0), torch.zeros(1, 6, 2), torch.ones(1, 6, dtype=torch.bool), DEST, 100.0, n_max=8)
    model = build_model("mappo", 8, ModelConfig(hidden=16, match_hint=True))
    assert torch.allclose(_points(model, obs) + torch.tensor([1.5, -0.7]), pos - DEST, atol=1e-5)


def test_a_shipped_policy_loads_unchanged_and_takes_another_shape_through_its_hint():
    """No shape given: the file's own (every shipped file predates shapes and reads as "default");
    a shape given: the scenario and the hint's points change, the weights do not."""
    from consdecaf.formations import formation_table
    from consdecaf.policy import bundled_policy_path, load_policy

    path = bundled_policy_path("consmac_n7_ce1.pt")
    plain, same, grid = load_policy(path), load_policy(path, shape="default"), load_policy(path, shape="grid")
    assert plain.model.config.match_hint and plain.model.config.slot_shape == "default"
    assert plain.env_config.get("shape", "default") == "default" and grid.env_config["shape"] == "grid"
    assert torch.equal(plain.model.hint.targets, same.model.hint.targets)
    assert torch.equal(grid.model.hint.targets, formation_table(plain.n_max, shape="grid")[0])
    for a, b in zip(plain.model.state_dict().values(), grid.model.state_dict().values()):
        assert torch.equal(a, b)


def test_map_hint_points_a_learned_drone_where_the_classical_controller_steers():
    """``map_hint``: a learned network's hint is the classical controller's point (the matching of
    the whole flooded map), not the matching of what the drone sees; the hint input is the offset
    to it. It needs the match hint and the map."""
    from consdecaf.controllers import ClassicalController

    n = 16
    classical = ClassicalController(n)
    student = build_model("mappo_relay", n, ModelConfig(hidden=16, relay_map=True, match_hint=True, map_hint=True))
    seen_only = build_model("mappo_relay", n, ModelConfig(hidden=16, relay_map=True, match_hint=True))
    dest = torch.tensor([0.0, 10.0])
    pos = dest + (torch.rand(1, n, 2, generator=torch.Generator().manual_seed(3)) * 2 - 1) * 2.5
    vel, active = torch.zeros_like(pos), torch.ones(1, n, dtype=torch.bool)
    message = None
    for _ in range(n):  # the map floods one hop per step; the student's message is the same map
        obs = build_observation(pos, vel, active, dest, 3.0, n, messages=message)
        _, message, _, _ = student(obs)
    obs = build_observation(pos, vel, active, dest, 3.0, n, messages=message)
    assert obs.visible.sum(-1).max() < n - 1
    point = student.own_point(obs)
    assert torch.allclose(point, classical.own_point(obs))
    assert len(torch.unique(point[0], dim=0)) == n                        # distinct points, as the classical
    assert len(torch.unique(seen_only.own_point(obs)[0], dim=0)) < n      # what it sees: two share one
    solved = student.encode_observation(obs)                   # a stored point (a rollout's) gives the same input
    assert torch.equal(_encode_with_point(student, obs, point), solved)
    with pytest.raises(ValueError, match="needs match_hint and relay_map"):
        ModelConfig(match_hint=True, map_hint=True)


def _encode_with_point(model, obs, point):
    """The encoded input with the hint's point given (as a rollout stores it)."""
    from dataclasses import replace

    return model.encode_observation(replace(obs, own_point=point))
