import torch

from consdecaf.models import ModelConfig, build_model
from consdecaf.models.base import RANK_KEY_Y, local_rank
from consdecaf.observation import build_observation, local_observation

DEST = torch.tensor([0.0, 10.0])


def test_local_rank_is_global_rank_when_everyone_is_visible():
    gen = torch.Generator().manual_seed(0)
    pos = torch.rand(6, 8, 2, generator=gen) * 4 - 2
    active = torch.ones(6, 8, dtype=torch.bool)
    active[:, 6:] = False
    obs = build_observation(pos, torch.zeros_like(pos), active, DEST, delta_obs=100.0)
    key = pos[..., 0] + RANK_KEY_Y * pos[..., 1]
    key = key.masked_fill(~active, float("inf"))
    global_rank = torch.argsort(torch.argsort(key, dim=-1), dim=-1)
    rank = local_rank(obs)
    assert torch.equal(rank[active], global_rank[active])


def test_local_rank_ignores_what_is_not_visible_and_matches_flight():
    pos = torch.tensor([[[0.0, 0.0], [-1.0, 0.0], [-5.0, 0.0], [1.0, 0.0]]])
    obs = build_observation(pos, torch.zeros_like(pos), torch.ones(1, 4, dtype=torch.bool), DEST, 2.0, n_max=8)
    assert local_rank(obs)[0].tolist() == [1, 0, 0, 1]  # drone 2 is out of range; 1 and 3 are 2 m apart
    single = local_observation(pos[0, 0], [0, 0], pos[0, 1:], torch.zeros(3, 2), DEST, 2.0, 8)
    assert local_rank(single).item() == 1


def test_model_with_rank_feature_masks_inactive_agents():
    model = build_model("consmac", 8, ModelConfig(hidden=16, message_size=8, distance_code=4, heads=2,
                                                  rank_feature=True))
    gen = torch.Generator().manual_seed(1)
    pos = torch.rand(2, 8, 2, generator=gen) * 3
    active = torch.ones(2, 8, dtype=torch.bool)
    active[:, 5:] = False
    obs = build_observation(pos, torch.zeros_like(pos), active, DEST, 3.0)
    mean, *_ = model(obs)
    assert mean.shape == (2, 8, 2) and torch.all(mean[:, 5:] == 0)
    assert model.encode_observation(obs).shape[-1] == model.obs_size


def _global_rank(pos):
    key = pos[..., 0] + RANK_KEY_Y * pos[..., 1]
    return torch.argsort(torch.argsort(key, dim=-1), dim=-1)


def test_relay_consensus_reaches_the_swarm_wide_rank_and_size_on_every_formed_shape():
    """At delta_obs 2 m no drone of a formed shape sees the whole swarm; local ranks disagree, the
    relayed ones converge to the swarm-wide rank and size within one pass over the swarm."""
    from consdecaf.formations import formation
    from consdecaf.models.base import relay_consensus

    gen = torch.Generator().manual_seed(2)
    for n in (5, 6, 7, 8):
        pos = formation(n).expand(200, n, 2) + (torch.rand(200, n, 2, generator=gen) * 2 - 1) * 0.1
        active = torch.ones(200, n, dtype=torch.bool)
        sent = torch.zeros(200, n, 3)  # one learned channel, then rank and size
        for _ in range(n):
            obs = build_observation(pos, torch.zeros_like(pos), active, DEST, 2.0, n_max=8, messages=sent)
            rank, size = relay_consensus(obs, 1, 8)
            sent = torch.stack([torch.zeros_like(rank), rank, size], dim=-1).float()
        assert torch.equal(rank, _global_rank(pos)), n
        assert torch.all(size == n), n
        assert not torch.equal(local_rank(obs), _global_rank(pos)), n  # the local rank alone is not enough


def test_relay_estimates_never_exceed_the_true_rank_and_silence_gives_local_information():
    from consdecaf.models.base import relay_consensus

    gen = torch.Generator().manual_seed(3)
    pos = torch.rand(300, 7, 2, generator=gen) * 4 - 2  # spawn-like, many drones out of range
    active = torch.ones(300, 7, dtype=torch.bool)
    obs = build_observation(pos, torch.zeros_like(pos), active, DEST, 2.0, n_max=8)
    rank, size = relay_consensus(obs, 0, 8)  # nothing received yet
    assert torch.equal(rank, local_rank(obs))  # between-count from the farthest predecessor
    sent = torch.stack([rank, size], dim=-1).float()
    for _ in range(7):
        obs = build_observation(pos, torch.zeros_like(pos), active, DEST, 2.0, n_max=8, messages=sent)
        rank, size = relay_consensus(obs, 0, 8)
        sent = torch.stack([rank, size], dim=-1).float()
    assert torch.all(rank <= _global_rank(pos)) and torch.all(rank >= local_rank(obs))
    assert torch.all(size <= 7)


def test_relay_rank_models_send_two_more_channels_and_mappo_falls_back_to_the_local_rank():
    cfg = dict(hidden=16, message_size=8, distance_code=4, heads=2, relay_rank=True)
    gen = torch.Generator().manual_seed(4)
    pos = torch.rand(2, 8, 2, generator=gen) * 3
    active = torch.ones(2, 8, dtype=torch.bool)
    active[:, 6:] = False
    obs = build_observation(pos, torch.zeros_like(pos), active, DEST, 2.0)
    for name in ("consmac", "consmac_no_ce", "tarmac", "tarmac_ce", "masia"):
        model = build_model(name, 8, ModelConfig(**cfg))
        assert model.message_size == 10 and model.learned_size == 8
        with torch.no_grad():
            mean, message, *_ = model(obs)
            obs2 = build_observation(pos, torch.zeros_like(pos), active, DEST, 2.0, messages=message)
            mean2, message2, *_ = model(obs2)
        assert message.shape == (2, 8, 10) and torch.all(message[:, 6:] == 0)
        relayed = message2[..., 8:][active]
        assert torch.equal(relayed, relayed.round()) and torch.all(relayed[:, 0] >= 0) and torch.all(relayed[:, 1] >= 1)
        for i in range(3):  # one drone in flight (batch of one, received copies) computes the same
            single = model(obs2.select((slice(1, 2), slice(i, i + 1))))
            torch.testing.assert_close(single[1][0, 0], message2[1, i], atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(single[0][0, 0], mean2[1, i], atol=1e-5, rtol=1e-5)
    mappo = build_model("mappo", 8, ModelConfig(**cfg))
    plain = build_model("mappo", 8, ModelConfig(**{**cfg, "relay_rank": False, "rank_feature": True}))
    assert mappo.message_size == 0 and mappo.obs_size == plain.obs_size
