"""``consdecaf bench env``: FormationEnv throughput against VMAS ``simple_spread`` in the same run.

Both environments step with random actions and compute observations and rewards every step, on
one torch thread by default. Each measurement runs for about ``--seconds`` and is repeated
``--repeats`` times; medians are reported, because these machines are shared and noisy.
"""

from __future__ import annotations

import json
import statistics
import time

import torch


def _rate(step, batch: int, seconds: float, steps: int) -> float:
    """env-steps/s of ``step()`` (one call advances ``batch`` episodes)."""
    step()
    if not steps:  # calibrate: about `seconds` of stepping
        t0, count = time.perf_counter(), 0
        while time.perf_counter() - t0 < min(0.3, seconds / 4):
            step()
            count += 1
        steps = max(3, int(count * seconds / max(time.perf_counter() - t0, 1e-9)))
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    return steps * batch / (time.perf_counter() - t0)


def _ours(num_envs: int, agents: int, compile: bool):
    from training.env import FormationEnv

    env = FormationEnv(num_envs=num_envs, seed=0, agents=agents, n_max=max(8, agents), compile=compile)
    env.reset()
    gen = torch.Generator().manual_seed(1)

    def step():
        env.step(torch.rand(num_envs, env.n_max, 2, generator=gen) - 0.5)

    step()  # compiles on first use when compile=True
    return step


def _vmas(num_envs: int, agents: int):
    import vmas

    env = vmas.make_env("simple_spread", num_envs=num_envs, device="cpu", continuous_actions=True,
                        n_agents=agents, seed=0)
    env.reset()

    def step():
        env.step([env.get_random_action(agent) for agent in env.agents])

    return step


def bench_env(args) -> int:
    from consdecaf.cli import CliError

    torch.set_num_threads(args.threads)
    try:
        import vmas  # noqa: F401
        have_vmas = not args.no_vmas
    except ImportError:
        have_vmas = False
        if not args.no_vmas:
            print("VMAS is not installed (pip install 'consdecaf[bench]'): measuring ours only")
    if args.agents < 2:
        raise CliError(f"--agents must be >= 2, got {args.agents}")

    rows = []
    for num_envs in args.num_envs:
        row = {"num_envs": num_envs, "agents": args.agents}
        makers = {"eager": lambda: _ours(num_envs, args.agents, False)}
        if not args.no_compile:
            makers["compiled"] = lambda: _ours(num_envs, args.agents, True)
        if have_vmas:
            makers["vmas"] = lambda: _vmas(num_envs, args.agents)
        steppers = {name: make() for name, make in makers.items()}
        for name, step in steppers.items():
            rates = [_rate(step, num_envs, args.seconds, args.steps) for _ in range(args.repeats)]
            row[f"{name}_env_steps_s"] = statistics.median(rates)
        row["best_env_steps_s"] = max(row["eager_env_steps_s"], row.get("compiled_env_steps_s", 0.0))
        row["agent_steps_s"] = row["best_env_steps_s"] * args.agents
        if have_vmas:
            row["ratio_vs_vmas"] = row["best_env_steps_s"] / row["vmas_env_steps_s"]
            row["eager_ratio_vs_vmas"] = row["eager_env_steps_s"] / row["vmas_env_steps_s"]
        rows.append(row)
        if not args.json:
            _print_row(row, have_vmas, header=len(rows) == 1)

    if args.json:
        print(json.dumps({"threads": args.threads, "repeats": args.repeats, "rows": rows}, indent=2))
    return 0


def _print_row(row: dict, have_vmas: bool, header: bool) -> None:
    cols = ["num_envs", "eager env-steps/s", "compiled env-steps/s", "agent-steps/s"]
    if have_vmas:
        cols += ["VMAS env-steps/s", "ours/VMAS", "eager/VMAS"]
    if header:
        print(" | ".join(f"{c:>20s}" for c in cols))
    values = [f"{row['num_envs']:>20d}", f"{row['eager_env_steps_s']:>20,.0f}",
              f"{row.get('compiled_env_steps_s', float('nan')):>20,.0f}", f"{row['agent_steps_s']:>20,.0f}"]
    if have_vmas:
        values += [f"{row['vmas_env_steps_s']:>20,.0f}", f"{row['ratio_vs_vmas']:>19.2f}x",
                   f"{row['eager_ratio_vs_vmas']:>19.2f}x"]
    print(" | ".join(values), flush=True)
