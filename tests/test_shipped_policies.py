"""Every policy file the package ships or a current result names loads, and the shipped ones fly
as they did when their fingerprints were recorded (``tests/shipped_fingerprint.py``)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from consdecaf.policy import bundled_policy_path, load_policy
from shipped_fingerprint import DATA, POLICIES, actions, evaluation

ROOT = Path(__file__).resolve().parents[1]
RECORDED = json.loads(DATA.read_text())
#: every policy file in consdecaf/policies and under the current (not archived) results
NAMED = sorted(p.relative_to(ROOT).as_posix() for p in [*(ROOT / "consdecaf/policies").glob("*.pt"),
                                                          *(ROOT / "docs/results").rglob("*.pt")]
               if "archive" not in p.parts)


def test_the_list_covers_the_shipped_and_the_result_policies():
    assert {Path(p).name for p in NAMED} >= set(POLICIES)
    assert any(p.startswith("docs/results/distill_bundled_student/policies/") for p in NAMED)


@pytest.mark.parametrize("path", NAMED)
def test_a_named_policy_loads_and_builds_its_scenario(path):
    from training.env import EnvConfig

    policy = load_policy(ROOT / path)
    EnvConfig(**policy.env_config)   # what eval, the experiments and distill build from the file
    lo, hi = policy.fleet_range
    assert 2 <= lo <= hi <= policy.n_max


@pytest.mark.parametrize("name", POLICIES)
def test_a_shipped_policy_reproduces_its_recorded_actions_and_evaluation(name):
    torch.set_num_threads(1)
    policy = load_policy(bundled_policy_path(name))
    want = torch.tensor(RECORDED[name]["actions"])
    torch.testing.assert_close(actions(policy).flatten(), want, atol=1e-5, rtol=0)
    got = evaluation(policy)
    assert got == pytest.approx(RECORDED[name]["evaluation"], rel=1e-5, abs=1e-6)


def test_a_version_1_file_loads_without_its_retired_fields_and_one_needing_them_is_refused(tmp_path):
    from consdecaf.policy import VERSION, PolicyError, read_policy_file

    data = torch.load(bundled_policy_path("consmac_n7_ce1.pt"), weights_only=True)
    assert data["version"] == 1 and data["model_config"]["match_frame"] == "destination"
    migrated = read_policy_file(bundled_policy_path("consmac_n7_ce1.pt"))
    assert migrated["version"] == VERSION
    assert "match_frame" not in migrated["model_config"] and "hd_reduce" not in migrated["env_config"]
    for key, field, value in (("model_config", "match_frame", "centroid"), ("env_config", "hd_reduce", "mean"),
                              ("env_config", "local_target", "matched")):
        bad = {**data, key: {**data[key], field: value}}
        torch.save(bad, tmp_path / "old.pt")
        with pytest.raises(PolicyError) as err:
            load_policy(tmp_path / "old.pt")
        message = str(err.value)
        assert f"{key}.{field} = {value!r} selects a removed behaviour" in message and "\n" not in message
    torch.save({**data, "version": VERSION + 1}, tmp_path / "new.pt")
    with pytest.raises(PolicyError, match=f"version {VERSION + 1}, this code reads 1 to {VERSION}"):
        load_policy(tmp_path / "new.pt")


def test_an_old_training_config_loads_without_its_retired_fields_and_one_needing_them_is_refused():
    from training.config import ConfigError, config_from_dict

    old = {"value_norm": True, "norm_advantages": True, "env": {"hd_reduce": "max", "local_target": "nearest"},
           "model": {"match_frame": "destination"}}
    assert config_from_dict(old) == config_from_dict({})
    for section, field, value in (("", "value_norm", False), ("", "norm_advantages", False),
                                  ("env", "local_target", "matched"), ("model", "match_frame", "centroid")):
        bad = {field: value} if not section else {section: {field: value}}
        with pytest.raises(ConfigError, match=f"{field} = {value!r} selects a removed behaviour"):
            config_from_dict(bad)
