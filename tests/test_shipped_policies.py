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
