"""Fingerprints of the shipped policies: deterministic actions for fixed starts, and a small
evaluation, as recorded in ``tests/data/shipped_policies.json``; ``tests/test_shipped_policies.py``
checks that the current code reproduces them. Rerun this module only when a policy file itself
changes: ``PYTHONPATH=. python tests/shipped_fingerprint.py``."""

from __future__ import annotations

import json
from pathlib import Path

import torch

DATA = Path(__file__).parent / "data" / "shipped_policies.json"
POLICIES = ("consmac_n7_ce1.pt", "mappo_af_5to8.pt", "student_spawn_5to8.pt")
STEPS = 30          #: steps of the action rollout
EVAL = {"episodes": 6, "seed": 4242}   #: the small evaluation
EVAL_KEYS = ("return", "success_rate", "formed_rate", "time_to_form_s", "distance_per_agent_m",
             "collisions", "final_hd", "final_distance_to_destination")


def starts(policy) -> tuple[int, torch.Tensor]:
    """Two fixed starts in the policy's spawn square: ``(agents, positions (2, n_max, 2))``."""
    g = torch.Generator().manual_seed(7)
    n = int(policy.fleet_range[1])
    pos = (torch.rand(2, policy.n_max, 2, generator=g) * 2 - 1) * 2.0
    return n, pos


@torch.no_grad()
def actions(policy) -> torch.Tensor:
    """``(STEPS, 2, n_max, 2)``: the policy's accelerations flying two swarms from ``starts``."""
    from training.env import EnvConfig, FormationEnv

    n, pos = starts(policy)
    env = FormationEnv(EnvConfig(**{**policy.env_config, "agents": (n, n)}), num_envs=2, seed=0)
    obs = env.reset(n_agents=n, positions=pos)
    out = []
    for _ in range(STEPS):
        accel, message, _, _ = policy.forward(obs)
        out.append(accel)
        obs, _, _, _ = env.step(accel, message)
    return torch.stack(out)


def evaluation(policy) -> dict:
    from training.env import EnvConfig
    from training.evaluate import evaluate

    result = evaluate(policy.model, EnvConfig(**policy.env_config), policy.action_scale, EVAL["episodes"],
                      seed=EVAL["seed"])
    return {k: result[k] for k in EVAL_KEYS}


def record() -> dict:
    from consdecaf.policy import bundled_policy_path, load_policy

    torch.set_num_threads(1)
    data = {}
    for name in POLICIES:
        policy = load_policy(bundled_policy_path(name))
        data[name] = {"actions": [round(float(x), 6) for x in actions(policy).flatten()],
                      "evaluation": evaluation(policy)}
    return data


if __name__ == "__main__":
    DATA.parent.mkdir(exist_ok=True)
    DATA.write_text(json.dumps(record(), indent=None) + "\n")
    print(f"wrote {DATA}")
