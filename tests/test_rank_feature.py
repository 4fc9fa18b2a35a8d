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
