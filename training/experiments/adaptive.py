"""Fig. 5: adaptive formation as drones drop out, Cons-DecAF vs MAPPO-AF.

Every episode starts with 8 agents; a random active agent is removed every ``interval`` steps
(default 100) down to 5, so an episode is ``4 * interval`` steps: 8 → 7 → 6 → 5 agents. Each
policy (normally the distilled students) flies the same episodes. Recorded per step: the
formation reward term ``-d_HD(P, Δ_f^n)`` to the shape of the *current* swarm size — eq. (1)
without its lag, so the best possible value is 0, as the paper plots it — and collisions.
Per drop-out (and for the initial formation) we report the recovery time: steps from the
drop-out until the swarm is formed again (HD under ``formed_tol``) in the new shape; a segment
that never re-forms is counted as unrecovered and excluded from the mean.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from consdecaf.policy import load_policy
from training.env import EnvConfig
from training.experiments.common import run_episodes, write_csv, write_text


def adaptive_run(policy, episodes: int = 100, interval: int = 100, start: int = 8, floor: int = 5,
                 seed: int = 2024) -> dict:
    """Fly one policy through the drop-out schedule; returns traces and per-segment statistics."""
    segments = start - floor + 1
    cfg = EnvConfig(**{**policy.env_config, "agents": (start, start), "dropout_interval": interval,
                       "dropout_floor": floor, "episode_length": interval * segments})
    _, _, trace = run_episodes(policy, cfg, episodes, seed, n_agents=start)
    reward = -trace["hd"]  # (T, E)
    seg_stats = []
    for k in range(segments):
        lo, hi = k * interval, (k + 1) * interval  # steps lo+1 .. hi are after drop-out k
        formed = trace["hd"][lo:hi] < cfg.formed_tol  # (interval, E)
        first = torch.where(formed.any(0), formed.float().argmax(0) + 1, torch.full_like(formed[0], -1, dtype=torch.long))
        recovered = first > 0
        n_now = trace["n_active"][lo]
        seg_stats.append({
            "segment": k, "agents": int(n_now.float().mean().round()),
            "recovered_rate": float(recovered.float().mean()),
            "recovery_steps": float(first[recovered].float().mean()) if bool(recovered.any()) else math.nan,
            "collisions": float(trace["new_contacts"][lo:hi].sum(0).float().mean()),
            "mean_hd_last_20": float(trace["hd"][hi - 20:hi].mean()),
        })
    return {"reward": reward, "n_active": trace["n_active"], "segments": seg_stats, "config": cfg}


def run_adaptive(policies: dict[str, str], out_dir: str, episodes: int = 100, interval: int = 100,
                 seed: int = 2024, log=print, guard=None) -> dict:
    """Run every named policy file, write ``adaptive.csv``, ``adaptive_summary.{csv,md}``, ``adaptive.png``.
    ``guard`` (a ``consdecaf.safety.SeparationGuard``) filters every policy's actions, as in flight."""
    results = {}
    for name, path in policies.items():
        policy = load_policy(path)
        policy.guard = guard
        results[name] = adaptive_run(policy, episodes, interval, seed=seed)
    out = Path(out_dir)
    T = next(iter(results.values()))["reward"].shape[0]
    rows = []
    for t in range(T):
        row = {"step": t + 1}
        for name, res in results.items():
            r = res["reward"][t]
            row[f"{name}_mean"] = float(r.mean())
            row[f"{name}_q25"] = float(r.quantile(0.25))
            row[f"{name}_q75"] = float(r.quantile(0.75))
        rows.append(row)
    write_csv(out / "adaptive.csv", rows)
    summary = [{"method": name, **seg} for name, res in results.items() for seg in res["segments"]]
    write_csv(out / "adaptive_summary.csv", summary)
    write_text(out / "adaptive_summary.md", summary_markdown(results))
    plot(results, out / "adaptive.png", interval)
    for name, res in results.items():
        log(f"{name}: " + "; ".join(f"{s['agents']} agents: recovered {s['recovered_rate']:.0%} in "
                                    f"{s['recovery_steps']:.1f} steps, {s['collisions']:.2f} collisions"
                                    for s in res["segments"]))
    return results


def summary_markdown(results: dict) -> str:
    lines = ["| method | segment | agents | re-formed | recovery (steps) | collisions | HD, last 20 steps (m) |\n",
             "|---|---:|---:|---:|---:|---:|---:|\n"]
    for name, res in results.items():
        for s in res["segments"]:
            label = "initial forming" if s["segment"] == 0 else f"after drop-out {s['segment']}"
            lines.append(f"| {name} | {label} | {s['agents']} | {s['recovered_rate']:.0%} | {s['recovery_steps']:.1f} "
                         f"| {s['collisions']:.2f} | {s['mean_hd_last_20']:.3f} |\n")
    for name, res in results.items():
        drops = [s for s in res["segments"] if s["segment"] > 0]
        rec = [s["recovery_steps"] for s in drops if not math.isnan(s["recovery_steps"])]
        lines.append(f"\n{name}: mean recovery after a drop-out {sum(rec) / len(rec) if rec else math.nan:.1f} steps, "
                     f"collisions per episode {sum(s['collisions'] for s in res['segments']):.2f}.")
    return "".join(lines) + "\n"


def plot(results: dict, path: Path, interval: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.6))
    for name, res in results.items():
        r = res["reward"]
        steps = torch.arange(1, r.shape[0] + 1)
        ax.plot(steps, r.mean(1), label=name)
        ax.fill_between(steps, r.quantile(0.25, dim=1), r.quantile(0.75, dim=1), alpha=0.25)
    for k in range(1, r.shape[0] // interval):
        ax.axvline(k * interval, color="grey", ls="--", lw=0.8)
    ax.set_xlabel("time step (dt = 0.1 s); one drone removed at each dashed line")
    ax.set_ylabel("formation reward −d_HD (best 0)")
    ax.set_title("Adaptive formation, 8 → 5 drones (mean, interquartile band)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
