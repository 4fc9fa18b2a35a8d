"""Diagnosis: fly the drop-out schedule (8 → 5) with the per-size teachers, each swarm steered by
the teacher of its current size (a centralized switch on the true size: for analysis only, no
drone could do this), and print the re-form rate per segment — what a student could reach.

    python scripts/adaptive_teachers_by_size.py consdecaf/policies/teacher_lag_n{5,6,7,8}.pt --episodes 200
"""

from __future__ import annotations

import argparse

import torch

from consdecaf.policy import load_policy
from training.experiments.adaptive import adaptive_run


class BySize:
    """A policy-like object: every row of the batch is acted on by the teacher for its size."""

    def __init__(self, teachers: dict[int, object]):
        self.teachers = teachers
        first = teachers[max(teachers)]
        self.model, self.env_config, self.guard = first.model, first.env_config, None

    @torch.no_grad()
    def forward(self, obs, agent_index=None):
        size = obs.active.sum(-1)
        accel = message = None
        for n, teacher in self.teachers.items():
            teacher.model.eval()
            a, m, _, _ = teacher.forward(obs)
            if accel is None:
                accel, message = torch.zeros_like(a), None if m is None else torch.zeros_like(m)
            rows = size == n
            accel[rows] = a[rows]
            if m is not None:
                message[rows] = m[rows]
        return accel, message, None, None


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("teachers", nargs="+", help="one fixed-size teacher policy file per size")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--interval", type=int, default=100)
    p.add_argument("--seed", type=int, default=2024, help="as consdecaf experiment adaptive")
    args = p.parse_args()
    teachers = {}
    for path in args.teachers:
        policy = load_policy(path)
        teachers[int(policy.env_config["agents"][0])] = policy
    res = adaptive_run(BySize(teachers), episodes=args.episodes, interval=args.interval, seed=args.seed)
    for s in res["segments"]:
        print(f"{s['agents']} drones: re-formed {s['recovered_rate']:.0%} in {s['recovery_steps']:.1f} steps, "
              f"{s['collisions']:.2f} collisions")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
