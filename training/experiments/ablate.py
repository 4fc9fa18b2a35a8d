"""Ablations: a policy evaluated with each hand-coded input switched off in turn.

For one policy and each swarm size asked for, on the same evaluation episodes (same scenario,
``n_max`` and seed, so the same spawns): the policy as it is; with each switch of
``consdecaf.ablation.switches_of`` off on its own; behind the separation guard; and the classical
controller (``consdecaf.controllers``) in the policy's own scenario, without and with the guard.
Writes ``<out>/<policy name>.md`` (a table, with the command that made it) and ``.json``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from consdecaf.ablation import SWITCHES, ablated, switches_of
from consdecaf.controllers import classical_policy, is_classical
from consdecaf.policy import bundled_policy_path, load_policy
from consdecaf.safety import SeparationGuard
from training.env import EnvConfig
from training.evaluate import evaluate
from training.experiments.common import write_text

COLUMNS = (("success_rate", "success", "{:.1%}"), ("formed_rate", "formed", "{:.1%}"),
           ("time_to_form_s", "time to form (s)", "{:.1f}"), ("distance_per_agent_m", "m / drone", "{:.2f}"),
           ("collisions", "contacts / ep", "{:.2f}"), ("final_hd", "final HD (m)", "{:.3f}"))


def policy_path(spec: str) -> str:
    """The file behind ``spec`` (``"bundled"`` → the bundled file); the classical spec as it is."""
    if is_classical(spec):
        return spec
    return str(bundled_policy_path()) if spec == "bundled" else spec


def default_sizes(env_config: dict) -> list[int]:
    """The sizes that make sense for a policy: its training size, or both ends of its range."""
    lo, hi = env_config.get("agents", (5, 8))
    return [int(hi)] if lo == hi else [int(hi), int(lo)]


def run_ablation(spec: str, episodes: int = 200, sizes: list[int] | None = None, seed: int = 12345,
                 guard_m: float = 0.4, log=print) -> dict:
    """Every row for every size; returns ``{"policy", "episodes", "seed", "rows": [...]}``."""
    path = policy_path(spec)
    policy = load_policy(path)
    env = EnvConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in policy.env_config.items()})
    sizes = sizes or default_sizes(policy.env_config)
    for n in sizes:
        if not 2 <= n <= env.n_max:
            raise ValueError(f"--agents {n}: the policy has {env.n_max} agent slots (2..{env.n_max})")
    guard = SeparationGuard(min_separation=guard_m)
    classical = None if is_classical(path) else classical_policy(f"classical:env={path}")
    rows = []

    scenario = {n: env.for_swarm(n) for n in sizes}   # beyond 8 drones grown as `consdecaf eval --agents N`

    def row(name: str, what: str, p, n: int, switches=(), guarded=False):
        with ablated(p.model, switches):
            result = evaluate(p.model, scenario[n], p.action_scale, episodes, n, seed=seed,
                              guard=guard if guarded else None)
        result.update(variant=name, what=what, agents=n)
        rows.append(result)
        log(f"n={n} {name:<18} success {result['success_rate']:.1%}, contacts {result['collisions']:.2f}, "
            f"final HD {result['final_hd']:.3f} m")

    for n in sizes:
        row("policy", "as trained", policy, n)
        for s in switches_of(policy.model):
            row(f"-{s}", SWITCHES[s], policy, n, [s])
        row("+guard", f"behind the {guard_m:g} m separation guard", policy, n, guarded=True)
        if classical is not None:
            row("classical", "classical controller, same scenario (no learning)", classical, n)
            row("classical +guard", f"classical controller behind the {guard_m:g} m guard", classical, n,
                guarded=True)
    return {"policy": path, "algo": policy.algo, "episodes": episodes, "seed": seed, "guard_m": guard_m,
            "delta_obs": env.delta_obs, "accel_lag": env.accel_lag,
            "episode_length": {n: c.episode_length for n, c in scenario.items()},
            "switches": switches_of(policy.model), "rows": rows}


def _steps(lengths) -> str:
    """``{n: steps}`` (or one number, as older results hold it) as the table's header says it."""
    if not isinstance(lengths, dict):
        return f"{lengths} steps"
    if len(set(lengths.values())) == 1:
        return f"{next(iter(lengths.values()))} steps"
    return ", ".join(f"{steps} steps at {n} drones" for n, steps in lengths.items())


def markdown(result: dict, command: str) -> str:
    lines = [f"# Ablations of `{result['policy']}` ({result['algo']})\n\n",
             f"Command: `{command}`\n\n",
             f"{result['episodes']} evaluation episodes per row (seed {result['seed']}; every row flies the same "
             f"spawns), {_steps(result['episode_length'])}, delta_obs {result['delta_obs']:g} m, acceleration lag "
             f"{result['accel_lag']:g} s; deterministic actions, no guard unless the row says so. "
             "A `-switch` row turns that input off (`consdecaf.ablation`); the classical rows fly the "
             "classical controller (`consdecaf.controllers`: flooded map, per-drone matching, PD) in the "
             "same scenario. Contacts: new pairs closer than delta_safe per episode.\n\n",
             "| agents | variant | what | " + " | ".join(c[1] for c in COLUMNS) + " |\n",
             "|---:|---|---|" + "---:|" * len(COLUMNS) + "\n"]
    for r in result["rows"]:
        cells = ["–" if isinstance(r[k], float) and math.isnan(r[k]) else fmt.format(r[k]) for k, _, fmt in COLUMNS]
        lines.append(f"| {r['agents']} | {r['variant']} | {r['what']} | " + " | ".join(cells) + " |\n")
    return "".join(lines)


def write_ablation(result: dict, out_dir: str, command: str) -> tuple[Path, Path]:
    name = Path(result["policy"]).stem if not is_classical(result["policy"]) else "classical"
    out = Path(out_dir)
    md, js = out / f"{name}.md", out / f"{name}.json"
    write_text(md, markdown(result, command))
    write_text(js, json.dumps({**result, "command": command}, indent=2) + "\n")
    return md, js
