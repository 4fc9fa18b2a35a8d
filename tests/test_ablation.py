"""Inference ablations (``consdecaf.ablation``) and ``consdecaf experiment ablate``."""

from __future__ import annotations

import json

import pytest
import torch

from consdecaf.ablation import ablated, switches_of
from consdecaf.models import MODELS, ModelConfig, build_model
from consdecaf.observation import build_observation

CONFIGS = {  # every switch appears in at least one of these
    "map+hint": dict(relay_map=True, match_hint=True),
    "rank relay": dict(relay_rank=True),
    "rank feature": dict(rank_feature=True),
}


def _swarm_obs(model, steps=3, n=6, seed=0):
    """A swarm of ``n`` after ``steps`` exchanges of the model's own messages (so the relay has data)."""
    gen = torch.Generator().manual_seed(seed)
    pos = (torch.rand(2, n, 2, generator=gen) * 2 - 1) * 2.0
    vel = torch.zeros_like(pos)
    active = torch.ones(2, n, dtype=torch.bool)
    message = torch.zeros(2, n, model.message_size) if model.message_size else None
    for _ in range(steps):
        obs = build_observation(pos, vel, active, torch.tensor([0.0, 10.0]), 2.0, n_max=8, messages=message)
        with torch.no_grad():
            _, message, *_ = model(obs)
    return obs


@pytest.mark.parametrize("config", list(CONFIGS))
@pytest.mark.parametrize("name", list(MODELS))
def test_every_switch_changes_what_the_model_does_and_is_undone_after(name, config):
    torch.manual_seed(0)
    model = build_model(name, 8, ModelConfig(hidden=16, message_size=8, distance_code=4, heads=2,
                                             **CONFIGS[config])).eval()
    obs = _swarm_obs(model)
    with torch.no_grad():
        mean, message, *_ = model(obs)
        for switch in switches_of(model):
            with ablated(model, [switch]):
                a_mean, a_message, *_ = model(obs)
            changed = not torch.allclose(a_mean, mean) or (
                message is not None and not torch.allclose(a_message, message))
            assert changed, f"{name} {config}: switching {switch} off changed nothing"
        again, *_ = model(obs)
    torch.testing.assert_close(again, mean)
    assert model.ablations == frozenset()


def test_switches_a_model_lacks_are_refused():
    model = build_model("mappo", 8, ModelConfig(hidden=16))
    assert switches_of(model) == []
    with pytest.raises(ValueError, match="no input to switch off for h"):
        with ablated(model, ["h"]):
            pass


def test_the_switches_of_the_shipped_policies():
    from consdecaf.policy import load_policy

    assert switches_of(load_policy("consdecaf/policies/consmac_n7_ce1.pt").model) == ["hint", "relay", "messages", "h"]
    assert switches_of(load_policy("consdecaf/policies/mappo_af_5to8.pt").model) == ["rank"]


def test_ablate_command_writes_the_table_and_json_with_its_command(tmp_path, capsys):
    from consdecaf.cli import main

    assert main(["experiment", "ablate", "consdecaf/policies/mappo_af_5to8.pt", "--episodes", "2",
                 "--agents", "5", "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "mappo_af_5to8.json").read_text())
    assert [r["variant"] for r in data["rows"]] == ["policy", "-rank", "+guard", "classical", "classical +guard"]
    assert "consdecaf experiment ablate consdecaf/policies/mappo_af_5to8.pt" in data["command"]
    text = (tmp_path / "mappo_af_5to8.md").read_text()
    assert data["command"] in text and text.count("\n| 5 |") == 5


def test_ablate_bad_input_is_one_line(tmp_path, capsys):
    from consdecaf.cli import main

    assert main(["experiment", "ablate", "classical", "--agents", "40", "--out", str(tmp_path)]) == 2
    assert main(["experiment", "ablate", str(tmp_path / "missing.pt"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "agent slots" in err[0] and "no such policy file" in err[1]


def test_beyond_8_drones_every_row_flies_the_scenario_grown_as_eval_grows_it(tmp_path):
    """``--agents 10`` on the classical controller: the rows fly ``EnvConfig.for_swarm(10)``, the
    scenario of ``consdecaf eval classical --agents 10``, and the table says its length."""
    from consdecaf.cli import main
    from consdecaf.controllers import DEFAULT_ENV
    from training.env import EnvConfig

    assert main(["experiment", "ablate", "classical", "--episodes", "1", "--agents", "5,10",
                 "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "classical.json").read_text())
    grown = EnvConfig(**{**DEFAULT_ENV, "agents": tuple(DEFAULT_ENV["agents"])}).for_swarm(10).episode_length
    assert grown > DEFAULT_ENV["episode_length"]
    assert data["episode_length"] == {"5": DEFAULT_ENV["episode_length"], "10": grown}
    assert f"{grown} steps at 10 drones" in (tmp_path / "classical.md").read_text()
