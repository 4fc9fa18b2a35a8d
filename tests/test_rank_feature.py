import pytest
import torch

from consdecaf.models import ModelConfig, build_model
from consdecaf.models.relay import RANK_KEY_Y, local_rank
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
    from consdecaf.models.relay import relay_consensus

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
    from consdecaf.models.relay import relay_consensus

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


def _fly(model, pos, active, steps):
    """Run ``model`` on a frozen swarm for ``steps`` steps, feeding its messages back; returns the
    last observation and the model's outputs on it."""
    message = None
    with torch.no_grad():
        for _ in range(steps):
            obs = build_observation(pos, torch.zeros_like(pos), active, DEST, 2.0, n_max=8, messages=message)
            out = model(obs)
            message = out[1]
    return obs, out


def test_slot_offsets_are_each_formation_in_rank_order():
    from consdecaf.formations import formation
    from consdecaf.models.hints import slot_offsets

    table = slot_offsets(8, spacing=1.5)
    for n in range(2, 9):
        rows = table[n, :n]
        key = rows[:, 0] + RANK_KEY_Y * rows[:, 1]
        assert torch.all(key[1:] > key[:-1]), n  # strictly increasing: every rank owns one slot
        points = formation(n, 1.5)
        assert torch.allclose(torch.sort(rows[:, 0]).values, torch.sort(points[:, 0]).values, atol=1e-6)
        assert torch.allclose(rows.mean(0), torch.zeros(2), atol=1e-6)


def _slot_hint(model, obs):
    return model.encode_observation(obs)[..., -4:-2] / 0.2  # the unclipped slot error (m)


def test_slot_hint_is_zero_exactly_when_every_drone_is_at_its_slot():
    """A formed swarm at the destination: with relayed ranks (delta_obs 2 m, where no drone sees
    everyone) every slot error converges to zero; moving one drone shows up in its own error."""
    from consdecaf.formations import formation

    cfg = ModelConfig(hidden=16, message_size=8, distance_code=4, heads=2, relay_rank=True, slot_hint=True)
    model = build_model("consmac", 8, cfg)
    gen = torch.Generator().manual_seed(5)
    pos = (formation(7)[torch.randperm(7, generator=gen)] + DEST).expand(3, 7, 2).clone()
    active = torch.ones(3, 7, dtype=torch.bool)
    obs, (_, message, *_) = _fly(model, pos, active, 8)
    assert torch.allclose(_slot_hint(model, obs), torch.zeros(3, 7, 2), atol=1e-5)
    pos[0, 2, 1] += 0.05  # small enough to keep every rank
    obs = build_observation(pos, torch.zeros_like(pos), active, DEST, 2.0, n_max=8, messages=message)
    error = _slot_hint(model, obs)
    assert torch.allclose(error[0, 2], torch.tensor([0.0, 0.05]), atol=1e-5)
    assert torch.allclose(error[0, [0, 1, 3, 4, 5, 6]], torch.zeros(6, 2), atol=1e-5)


def test_slot_hint_without_messages_uses_the_local_rank_and_a_mismatched_spacing_is_refused():
    from consdecaf.formations import formation
    from training.config import ConfigError, TrainConfig

    model = build_model("mappo", 8, ModelConfig(hidden=16, slot_hint=True))
    assert model.local_rank_input and model.message_size == 0
    pos = (formation(6) + DEST).unsqueeze(0)
    obs = build_observation(pos, torch.zeros_like(pos), torch.ones(1, 6, dtype=torch.bool), DEST, 100.0, n_max=8)
    assert torch.allclose(_slot_hint(model, obs), torch.zeros(1, 6, 2), atol=1e-5)  # everyone visible
    with pytest.raises(ConfigError, match="slot_spacing"):
        TrainConfig(model=dict(slot_hint=True), env=dict(spacing=1.5))


def _run_map(pos, active, steps, sent=None):
    from consdecaf.models.relay import map_channels, relay_map

    B, A, _ = pos.shape
    ids = torch.arange(A).expand(B, A)
    sent = torch.zeros(B, A, map_channels(8)) if sent is None else sent
    for _ in range(steps):
        obs = build_observation(pos, torch.zeros_like(pos), active, DEST, 2.0, n_max=8, messages=sent)
        rank, size, table = relay_map(obs, 0, 8, ids)
        sent = table.flatten(-2)
    return rank, size, sent


def test_relay_map_stays_swarm_consistent_where_the_rank_relay_breaks():
    """Formed shapes jittered by +-0.4 m at delta_obs 2 m: some drone misses its predecessor, so
    the rank relay undercounts; the flooded map only needs the link graph to be connected."""
    from consdecaf.formations import formation
    from consdecaf.models.relay import relay_consensus

    gen = torch.Generator().manual_seed(6)
    for n in (5, 6, 7, 8):
        pos = formation(n).expand(300, n, 2) + (torch.rand(300, n, 2, generator=gen) * 2 - 1) * 0.4
        active = torch.ones(300, n, dtype=torch.bool)
        rank, size, _ = _run_map(pos, active, n)
        assert torch.equal(rank, _global_rank(pos)) and torch.all(size == n), n
        sent = torch.zeros(300, n, 2)
        for _ in range(n):
            obs = build_observation(pos, torch.zeros_like(pos), active, DEST, 2.0, n_max=8, messages=sent)
            r, s = relay_consensus(obs, 0, 8)
            sent = torch.stack([r, s], dim=-1).float()
        assert not (torch.equal(r, _global_rank(pos)) and torch.all(s == n)), n


def test_relay_map_forgets_a_dropped_drone_and_silence_knows_only_itself():
    from consdecaf.formations import formation

    pos = formation(7).unsqueeze(0).clone()
    active = torch.ones(1, 7, dtype=torch.bool)
    rank, size, sent = _run_map(pos, active, 1)  # first step: only itself and what was heard (nothing)
    assert torch.all(size == 1) and torch.all(rank == 0)
    rank, size, sent = _run_map(pos, active, 8, sent)
    assert torch.all(size == 7)
    victim = int(torch.argmax(pos[0, :, 0] + RANK_KEY_Y * pos[0, :, 1]))  # the last in the order
    active[0, victim] = False
    pos[0, victim] = 0.0
    rank, size, sent = _run_map(pos, active, 8, sent * active.unsqueeze(-1))  # its link goes silent
    keep = active[0]
    assert torch.all(size[0, keep] == 6)
    assert torch.equal(rank[0, keep], _global_rank(pos[:, keep])[0])


@pytest.mark.parametrize("hint", ["slot_hint", "match_hint"])
def test_relay_map_model_in_flight_matches_the_swarm_batch(hint):
    """A drone in flight passes its own id (``agent_index``); with it, one drone's forward equals its
    row of the swarm batch, message (the map) included — with either hint (Table II's HD policies
    relay the map and use the match hint)."""
    from consdecaf.formations import formation

    cfg = ModelConfig(hidden=16, message_size=8, distance_code=4, heads=2, relay_map=True, **{hint: True})
    for name in ("consmac", "mappo_relay"):
        model = build_model(name, 8, cfg)
        assert model.message_size == model.learned_size + 24
        pos = (formation(6) + DEST).unsqueeze(0).expand(2, 6, 2).clone()
        pos[1] += 0.2
        active = torch.ones(2, 6, dtype=torch.bool)
        obs, (mean, message, *_) = _fly(model, pos, active, 4)
        with torch.no_grad():
            for i in range(6):
                single = model(obs.select((slice(1, 2), slice(i, i + 1))), torch.tensor([[i]]))
                torch.testing.assert_close(single[1][0, 0], message[1, i], atol=1e-5, rtol=1e-5)
                torch.testing.assert_close(single[0][0, 0], mean[1, i], atol=1e-5, rtol=1e-5)


def test_size_from_the_map_never_overcounts_a_moving_swarm_where_the_rank_relay_does():
    """Drones flying from their spawn to the shape reorder along x + 0.3 y every step; the rank relay
    orders by stale ranks and then overcounts the swarm (so a match hint would target the wrong
    shape), the flooded map counts ids and cannot (docs/results/table2/README.md)."""
    from consdecaf.formations import formation
    from consdecaf.models.relay import map_channels, relay_consensus, relay_map

    gen = torch.Generator().manual_seed(3)
    B, n, steps = 200, 7, 30
    start = (torch.rand(B, n, 2, generator=gen) * 2 - 1) * 2.0
    goal = formation(n)[torch.argsort(torch.rand(B, n, generator=gen), dim=-1)]
    active = torch.ones(B, n, dtype=torch.bool)
    ids = torch.arange(n).expand(B, n)
    sent_map, sent_rank = torch.zeros(B, n, map_channels(8)), torch.zeros(B, n, 2)
    over_map = over_rank = 0
    for t in range(steps):
        pos = start + (goal - start) * min(1.0, (t + 1) / 20)
        obs = build_observation(pos, torch.zeros_like(pos), active, DEST, 3.0, n_max=8, messages=sent_map)
        _, size, table = relay_map(obs, 0, 8, ids)
        sent_map = table.flatten(-2)
        over_map += int((size > n).sum())
        obs = build_observation(pos, torch.zeros_like(pos), active, DEST, 3.0, n_max=8, messages=sent_rank)
        r, s = relay_consensus(obs, 0, 8)
        sent_rank = torch.stack([r, s], dim=-1).float()
        over_rank += int((s > n).sum())
    assert over_map == 0 and torch.all(size == n)  # formed at the end: every drone counts all seven
    assert over_rank > 0
