"""Table II: formation cost of Hausdorff (HD) vs point-to-point (PTP) rewards, with the oracle bound.

For each swarm size n and formation metric, a policy is trained (or loaded from an earlier run of
this experiment) at ``delta_obs`` = 3 m with the recipe of ``presets/table2.toml`` and flown for 50
evaluation episodes. We report, as the paper does, the average moving distance per agent and the
time steps until the formation is formed, and add a third row the paper lacks: the centralized
oracle bound (``consdecaf.metrics.oracle_bound``) on the same initial positions — the mean move per
drone of the assignment that minimises the largest move, and the rest-to-rest steps of that move
under the acceleration limit — so each learned number has a "how far from perfect" ratio beside it.

Scenario choices (ours; how they came about: docs/results/table2*.md and table2*/README.md):
* The table measures forming, not travelling: the destination is the spawn centre (0, 0), so the
  distance flown is formation cost only and comparable with the oracle's pure formation move.
* Both metrics get per-agent credit (``EnvConfig.local_reward``: HD, each drone's distance to its
  nearest point; PTP, to its own slot) and the separation charge (``local_collision``,
  ``proximity_radius``), so neither learns by flying through the other drones.
* Each metric gets the symmetry breaker it needs (``METRIC_MODEL``). Under PTP an agent must know
  which slot is its own, so it gets its one-hot slot index (``ModelConfig.agent_id``). Under HD no
  slot is assigned: each drone solves the min-sum matching of itself and the drones it sees to the
  shape's points (``ModelConfig.match_hint``) for the swarm size it counts on the flooded map its
  messages carry (``ModelConfig.relay_map``).
* Distance and time are averaged over the episodes that formed (HD or PTP under ``formed_tol``);
  the share that formed is reported beside them, and each ratio to the oracle uses the oracle on
  those same episodes.
* New contacts per episode (pairs of drones coming closer than ``delta_safe``, whole episode) are
  reported beside them, and ``guard`` flies every policy behind the separation guard
  (``consdecaf.safety``), as ``consdecaf fly --guard`` does, so both metrics can be compared at the
  same safety.
"""

from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path

import torch

from consdecaf.metrics import oracle_bound
from consdecaf.policy import load_policy
from training.env import EnvConfig
from training.experiments.common import run_episodes, write_csv, write_text

PAPER = {  # paper Table II: (distance, time) for PTP and HD, n = 5..8
    "ptp_distance": {5: 1.81, 6: 2.47, 7: 2.72, 8: 2.84}, "hd_distance": {5: 0.76, 6: 1.13, 7: 1.64, 8: 1.37},
    "ptp_time": {5: 27.10, 6: 41.52, 7: 43.00, 8: 53.44}, "hd_time": {5: 12.62, 6: 17.26, 7: 29.02, 8: 35.72},
}


PRESET = Path(__file__).parent / "presets" / "table2.toml"

#: each metric's model: the symmetry breaker it needs (docs/results/table2/README.md)
METRIC_MODEL = {
    # HD: no slot is assigned; each drone solves the matching of what it sees to the shape's
    # points for the swarm size its flooded map counts (match hint + relay_map)
    "hd": ("mappo_relay", {"relay_map": True, "relay_rank": False, "match_hint": True}),
    # PTP: a drone must know its slot: its one-hot slot index (slot k of the shape is drone k's)
    "ptp": ("mappo", {"agent_id": True, "relay_rank": False}),
}


def train_config(n: int, metric: str, run_dir: Path, updates: int | None, time_budget_s: float | None,
                 seed: int, overrides: dict | None = None):
    """The training config of one Table II run: ``presets/table2.toml`` with the swarm size,
    ``metric``'s model (``METRIC_MODEL``), the seed and ``overrides`` (``section.field`` keys);
    ``updates`` / ``time_budget_s`` of None keep the preset's."""
    from training.config import config_from_dict, load_toml

    data = load_toml(PRESET)
    algo, model = METRIC_MODEL[metric]
    data.update({"algo": algo, "seed": seed, "out": str(run_dir)})
    data["env"].update({"agents": [n, n], "metric": metric})
    data["model"].update(model)
    if updates is not None:
        data["updates"] = updates
    if time_budget_s is not None:
        data["time_budget_s"] = time_budget_s
    for key, value in (overrides or {}).items():
        section, _, name = key.rpartition(".")
        (data.setdefault(section, {}) if section else data)[name] = value
    return config_from_dict(data)


def formation_cost(policy, env_config: EnvConfig, n: int, episodes: int, seed: int) -> dict:
    """Learned and oracle formation cost over the same ``episodes`` initial positions."""
    init_pos, init_active, trace = run_episodes(policy, env_config, episodes, seed, n_agents=n)
    formed_at = trace["formed_at"][-1]  # first formed step, -1 if never
    formed = formed_at > 0
    steps = formed_at.clamp(min=1)
    travelled = trace["travelled"][steps - 1, torch.arange(len(steps))]  # mean per agent until formed
    oracle = oracle_bound(init_pos.double(), mask=init_active, spacing=env_config.spacing, shape=env_config.shape,
                          accel_limit=env_config.accel_limit, speed_limit=env_config.speed_limit)
    o_dist, o_time = oracle["mean_distance"].float(), (oracle["time"] / env_config.dt).float()
    nan = torch.tensor(math.nan)
    mean = lambda x: x[formed].mean() if bool(formed.any()) else nan  # noqa: E731
    return {"distance": float(mean(travelled)), "time_steps": float(mean(steps.float())),
            "formed_rate": float(formed.float().mean()),
            "contacts": float(trace["new_contacts"].sum(0).float().mean()),
            "distance_vs_oracle": float(mean(travelled) / mean(o_dist)),
            "time_vs_oracle": float(mean(steps.float()) / mean(o_time)),
            "oracle_distance": float(o_dist.mean()), "oracle_time_steps": float(o_time.mean()),
            "oracle_largest_move": float(oracle["distance"].mean())}


def scenario(n: int, overrides: dict | None = None) -> EnvConfig:
    """Table II's environment for ``n`` drones: the ``env`` section of ``presets/table2.toml``."""
    from training.config import load_toml

    env = dict(load_toml(PRESET)["env"])
    env.update({k.partition(".")[2]: v for k, v in (overrides or {}).items() if k.startswith("env.")})
    return EnvConfig(**{**env, "agents": (n, n)})


def run_table2(runs_dir: str, out_dir: str, sizes=(5, 6, 7, 8), metrics=("hd", "ptp"), updates: int | None = None,
               time_budget_s: float | None = None, episodes: int = 50, seed: int = 0, train: bool = True,
               overrides: dict | None = None, progress_bar: bool = True, log=print, guard=None,
               policies: dict[str, str] | None = None) -> list[dict]:
    """Train (or reuse) one policy per (n, metric) (``train_config``), evaluate (behind ``guard``, a
    ``consdecaf.safety.SeparationGuard``, when given), write CSV + Markdown. ``policies`` (label →
    policy file or ``"classical[:OPTIONS]"``) are flown too, untrained, in Table II's scenario
    (``scenario``) on the same episodes, each as one more row under its label."""
    from consdecaf.controllers import classical_policy, is_classical
    from training.train import train as train_run

    rows = []
    for n in sizes:
        row = {"n": n}
        for label, spec in (policies or {}).items():
            env_cfg = scenario(n, overrides)
            policy = classical_policy(spec, asdict(env_cfg)) if is_classical(spec) else load_policy(spec)
            policy.guard = guard
            cost = formation_cost(policy, env_cfg, n, episodes, seed=seed + 777)
            row.update(_cost_row(label, cost, math.nan))
            row["oracle_distance"], row["oracle_time"] = cost["oracle_distance"], cost["oracle_time_steps"]
        for metric in metrics:
            run_dir = Path(runs_dir) / f"{metric}_n{n}"
            policy_path = run_dir / "policy.pt"
            if not policy_path.exists():
                if not train:
                    raise FileNotFoundError(f"{policy_path} missing (run without --no-train to train it)")
                cfg = train_config(n, metric, run_dir, updates, time_budget_s, seed, overrides)
                log(f"training {cfg.algo} with the {metric.upper()} reward for n={n} -> {run_dir}")
                train_run(cfg, progress_bar=progress_bar, command=f"consdecaf experiment table2 (n={n}, {metric})")
            policy = load_policy(policy_path)
            policy.guard = guard
            env_cfg = EnvConfig(**{**policy.env_config, "agents": (n, n)})
            cost = formation_cost(policy, env_cfg, n, episodes, seed=seed + 777)
            row.update(_cost_row(metric, cost, policy.provenance.get("wall_s", math.nan)))
            row["oracle_distance"], row["oracle_time"] = cost["oracle_distance"], cost["oracle_time_steps"]
        rows.append(row)
        log(f"n={n}: " + ", ".join(f"{k}={v:.3g}" for k, v in row.items() if k != "n"))
    out = Path(out_dir)
    metrics = (*(policies or {}), *metrics)
    write_csv(out / "table2.csv", rows)
    note = (f"Every policy flown behind the separation guard keeping {guard.min_separation:g} m "
            f"(`consdecaf.safety`).\n\n" if guard is not None else "")
    write_text(out / "table2.md", note + markdown(rows, metrics))
    return rows


def _label(metric: str) -> str:
    """``hd`` → ``HD``; a policy's label (``--policy LABEL=...``) as it is."""
    return metric.upper() if metric in ("hd", "ptp") else metric


def _cost_row(label: str, cost: dict, train_wall_s: float) -> dict:
    return {f"{label}_distance": cost["distance"], f"{label}_time": cost["time_steps"],
            f"{label}_formed_rate": cost["formed_rate"], f"{label}_contacts": cost["contacts"],
            f"{label}_distance_vs_oracle": cost["distance_vs_oracle"], f"{label}_time_vs_oracle": cost["time_vs_oracle"],
            f"{label}_train_wall_s": train_wall_s}


def markdown(rows: list[dict], metrics=("hd", "ptp")) -> str:
    sizes = [r["n"] for r in rows]
    head = "| | " + " | ".join(f"n = {n}" for n in sizes) + " |\n|---|" + "---:|" * len(sizes) + "\n"

    def num(x: float, fmt: str) -> str:
        return "–" if math.isnan(x) else f"{x:{fmt}}"

    def block(title: str, what: str, fmt: str) -> list[str]:
        lines = [f"\n**{title}** — ours, over episodes that formed (ratio to the oracle)\n\n", head]
        for metric in metrics:
            cells = [num(r[f"{metric}_{what}"], fmt) if math.isnan(r[f"{metric}_{what}"]) else
                     f"{r[f'{metric}_{what}']:{fmt}} ({r[f'{metric}_{what}_vs_oracle']:.2f}×)" for r in rows]
            lines.append(f"| {_label(metric)} | " + " | ".join(cells) + " |\n")
        lines.append("| oracle | " + " | ".join(f"{r[f'oracle_{what}']:{fmt}}" for r in rows) + " |\n")
        for metric in [m for m in metrics if m in ("hd", "ptp")] or ["hd", "ptp"]:  # the paper's, for reference
            paper = PAPER[f"{metric}_{what}"]
            lines.append(f"| paper {metric.upper()} | " + " | ".join(f"{paper.get(n, math.nan):.2f}" for n in sizes) + " |\n")
        return lines

    lines = block("Average moving distance per agent until formed (m)", "distance", ".2f")
    lines += block("Time steps until formed (dt = 0.1 s)", "time", ".1f")
    lines += ["\n**Episodes that formed at all**\n\n", head]
    for metric in metrics:
        lines.append(f"| {_label(metric)} | " + " | ".join(f"{r[f'{metric}_formed_rate']:.0%}" for r in rows) + " |\n")
    lines += ["\n**New contacts per episode** (closer than delta_safe, whole episode)\n\n", head]
    for metric in metrics:
        lines.append(f"| {_label(metric)} | " + " | ".join(f"{r[f'{metric}_contacts']:.2f}" for r in rows) + " |\n")
    return "".join(lines).lstrip("\n")
