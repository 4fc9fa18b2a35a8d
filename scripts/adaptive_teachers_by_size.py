"""Diagnosis: fly the drop-out schedule (8 → 5) with the per-size teachers, each swarm steered by
the teacher of its current size (``training.distill.TeachersBySize``: a switch on the true size,
for analysis only, no drone could do this), and print the re-form rate per segment — what a
student could reach.

    python scripts/adaptive_teachers_by_size.py docs/results/distill_bundled_student/policies/teacher_lag_n{5,6,7,8}.pt --episodes 200
"""

from __future__ import annotations

import argparse

from consdecaf.policy import Policy, load_policy
from training.distill import TeachersBySize
from training.experiments.adaptive import adaptive_run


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
    ref = teachers[max(teachers)]
    switch = Policy(TeachersBySize(teachers), ref.algo, ref.env_config, ref.action_scale)
    res = adaptive_run(switch, episodes=args.episodes, interval=args.interval, seed=args.seed)
    for s in res["segments"]:
        print(f"{s['agents']} drones: re-formed {s['recovered_rate']:.0%} in {s['recovery_steps']:.1f} steps, "
              f"{s['collisions']:.2f} collisions")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
