import pytest
import torch

from consdecaf.observation import build_observation, global_observation, local_observation, observation_size

DEST = torch.tensor([0.0, 10.0])


def _world(B=16, A=8, seed=0):
    gen = torch.Generator().manual_seed(seed)
    pos = torch.rand(B, A, 2, generator=gen) * 6 - 3
    vel = torch.randn(B, A, 2, generator=gen)
    active = torch.rand(B, A, generator=gen) > 0.25
    active[:, :2] = True
    msgs = torch.randn(B, A, 5, generator=gen)
    return pos, vel, active, msgs


def test_shapes():
    pos, vel, active, msgs = _world()
    obs = build_observation(pos, vel, active, DEST, 2.0, messages=msgs)
    assert obs.flat().shape == (16, 8, observation_size(8))
    assert obs.neighbours.shape == (16, 8, 7, 6)
    assert obs.messages.shape == (16, 8, 7, 5) and obs.own_message.shape == (16, 8, 5)
    assert obs.global_obs.shape == (16, 8, 4)


def test_visibility_range_order_and_masks():
    pos, vel, active, msgs = _world()
    delta = 2.0
    obs = build_observation(pos, vel, active, DEST, delta, messages=msgs)
    B, A = active.shape
    for b in range(B):
        for i in range(A):
            if not active[b, i]:
                assert not obs.visible[b, i].any()
                assert torch.all(obs.flat()[b, i] == 0) and torch.all(obs.own_message[b, i] == 0)
                continue
            truth = sorted((float((pos[b, j] - pos[b, i]).norm()), j) for j in range(A)
                           if j != i and active[b, j] and float((pos[b, j] - pos[b, i]).norm()) < delta)
            k = len(truth)
            assert int(obs.visible[b, i].sum()) == k
            assert obs.visible[b, i, :k].all()  # visible rows come first
            assert obs.neighbour_index[b, i, :k].tolist() == [j for _, j in truth]
            assert torch.allclose(obs.distance[b, i, :k], torch.tensor([d for d, _ in truth]), atol=1e-5)
            assert (obs.distance[b, i, :k] < delta).all()
            assert torch.all(torch.diff(obs.distance[b, i, :k]) >= 0)  # nearest first
            for slot, (_, j) in enumerate(truth):
                assert torch.allclose(obs.neighbours[b, i, slot, :2], pos[b, j] - pos[b, i], atol=1e-6)
                assert torch.allclose(obs.neighbours[b, i, slot, 2:4], vel[b, j] - vel[b, i], atol=1e-6)
                assert torch.equal(obs.messages[b, i, slot], msgs[b, j])
            assert torch.all(obs.neighbours[b, i, k:] == 0) and torch.all(obs.messages[b, i, k:] == 0)
            assert torch.all(obs.neighbour_index[b, i, k:] == -1)


def test_strictly_less_than_delta_obs():
    pos = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [0.0, 1.999]]])
    obs = build_observation(pos, torch.zeros_like(pos), torch.ones(1, 3, dtype=torch.bool), DEST, 2.0)
    assert obs.neighbour_index[0, 0].tolist() == [2, -1]  # exactly 2.0 m away is not visible


def test_global_observation_sorted_by_x_with_inactive_last():
    pos, vel, active, _ = _world()
    g = global_observation(pos, vel, active, DEST)
    for b in range(len(pos)):
        idx = [j for j in torch.argsort(pos[b, :, 0]).tolist() if active[b, j]]
        expected = torch.cat([pos[b, idx] - DEST, vel[b, idx]], dim=-1)
        n = len(idx)
        assert torch.allclose(g[b, :n], expected, atol=1e-6)
        assert torch.all(g[b, n:] == 0)
        assert torch.all(torch.diff(g[b, :n, 0]) >= 0)


def test_single_drone_call_matches_batched():
    pos, vel, active, msgs = _world(B=4)
    obs = build_observation(pos, vel, active, DEST, 2.5, messages=msgs)
    for b in range(4):
        for i in range(8):
            if not active[b, i]:
                continue
            others = [j for j in range(8) if j != i and active[b, j]]
            single = local_observation(pos[b, i], vel[b, i], pos[b, others], vel[b, others], DEST, 2.5, 8,
                                       own_message=msgs[b, i], neighbour_messages=msgs[b, others])
            assert torch.allclose(single.flat()[0, 0], obs.flat()[b, i], atol=1e-6)
            assert torch.allclose(single.messages[0, 0], obs.messages[b, i], atol=1e-6)
            assert torch.equal(single.visible[0, 0], obs.visible[b, i])


def test_single_drone_with_no_neighbours_and_padding():
    single = local_observation([1.0, 2.0], [0.1, 0.0], torch.zeros(0, 2), torch.zeros(0, 2), DEST, 3.0, 8)
    assert single.flat().shape == (1, 1, observation_size(8))
    assert not single.visible.any()
    assert torch.allclose(single.own[0, 0], torch.tensor([1.0, -8.0, 0.1, 0.0]))


@pytest.mark.parametrize("delta", [0.0, -1.0])
def test_bad_delta_obs(delta):
    pos, vel, active, _ = _world(B=1)
    with pytest.raises(ValueError, match="delta_obs"):
        build_observation(pos, vel, active, DEST, delta)


def test_more_agents_than_n_max():
    pos, vel, active, _ = _world(B=1)
    with pytest.raises(ValueError, match="n_max"):
        build_observation(pos, vel, active, DEST, 2.0, n_max=5)
