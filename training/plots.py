"""Learning curves from run directories (``metrics.csv`` + ``config.toml``), mean and spread over seeds."""

from __future__ import annotations

import csv
import math
import tomllib
from collections import defaultdict
from dataclasses import fields
from pathlib import Path

import numpy as np


class PlotError(ValueError):
    pass


def read_run(run: str | Path) -> tuple[dict, dict[str, np.ndarray]]:
    """``(config dict, {column: array})`` of one run directory, or of a bare ``metrics.csv`` copy
    (e.g. one kept under docs/results; its config is then empty)."""
    run = Path(run)
    csv_path = run if run.suffix == ".csv" else run / "metrics.csv"
    if not csv_path.is_file():
        raise PlotError(f"{run}: no metrics.csv (is it a `consdecaf train --out` directory?)")
    config = {}
    if (csv_path.parent / "config.toml").is_file() and csv_path.name == "metrics.csv":
        config = tomllib.loads((csv_path.parent / "config.toml").read_text())
    with open(csv_path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise PlotError(f"{run}: metrics.csv has no rows yet")
    cols = {k: np.array([float(r[k]) if r.get(k) not in (None, "") else math.nan for r in rows]) for k in rows[0]}
    return config, cols


def _label(config: dict, key: str) -> str:
    """The value of config field ``key``; for ``"a,b"`` the values of both (``"x, b=y"``)."""
    keys = [k.strip() for k in key.split(",") if k.strip()]
    if len(keys) > 1:
        return ", ".join([_label(config, keys[0])] + [f"{k}={_label(config, k)}" for k in keys[1:]])
    for table in (config, config.get("env", {}), config.get("model", {})):
        if key in table:
            return str(table[key])
    from training.config import SECTIONS, _default  # a run older than the field: its default

    for cls in SECTIONS.values():
        for f in fields(cls):
            if f.name == key:
                return str(_default(f))
    return "?"


def curve_groups(runs, metric: str, x: str, label: str):
    """``{label: [(x, y), ...]}`` with NaN rows of ``metric`` dropped."""
    groups = defaultdict(list)
    for run in runs:
        config, cols = read_run(run)
        if metric not in cols:
            raise PlotError(f"{run}: metrics.csv has no column {metric!r}; columns: {', '.join(cols)}")
        keep = ~np.isnan(cols[metric])
        if keep.any():
            groups[_label(config, label)].append((cols[x][keep], cols[metric][keep]))
    return groups


def mean_spread(curves, points: int = 100):
    """Interpolate every seed's curve onto a common x grid (up to the shortest run): mean, min, max."""
    hi = min(c[0][-1] for c in curves)
    lo = max(c[0][0] for c in curves)
    grid = np.linspace(lo, hi, points) if hi > lo else np.array([lo])
    ys = np.stack([np.interp(grid, cx, cy) for cx, cy in curves])
    return grid, ys.mean(0), ys.min(0), ys.max(0)


def plot_curves(runs, out: str, metric: str = "eval_success", x: str = "wall_s", label: str = "algo",
                title: str | None = None, ax=None) -> dict[str, int]:
    """Draw one line per label (mean over its runs) with a min–max band; returns runs per label."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = curve_groups(runs, metric, x, label)
    if not groups:
        raise PlotError(f"no run has values in column {metric!r} yet")
    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for name, curves in sorted(groups.items()):
        grid, mean, low, high = mean_spread(curves)
        line, = ax.plot(grid / (60.0 if x == "wall_s" else 1.0), mean, label=f"{name} (n={len(curves)})")
        ax.fill_between(grid / (60.0 if x == "wall_s" else 1.0), low, high, color=line.get_color(), alpha=0.2)
    ax.set_xlabel({"wall_s": "wall clock (min)", "update": "update", "agent_steps": "agent steps"}[x])
    ax.set_ylabel(metric)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    if own:
        fig.tight_layout()
        fig.savefig(out, dpi=120)
        plt.close(fig)
    return {k: len(v) for k, v in groups.items()}


def run_summary(run: str | Path, threshold: float = 0.9) -> dict:
    """What a results table reads off one run's ``metrics.csv``: updates and wall clock done, the
    first evaluation at or above ``threshold`` success (update, minutes; None if never), and the
    last evaluation's success and collisions."""
    config, cols = read_run(run)
    success = cols.get("eval_success", np.full(len(cols["update"]), np.nan))
    hit = np.flatnonzero(success >= threshold)  # NaN (no evaluation that update) compares False
    first = {"update": int(cols["update"][hit[0]]), "minutes": float(cols["wall_s"][hit[0]] / 60.0)} if hit.size else None
    evaluated = np.flatnonzero(~np.isnan(success))
    last = int(evaluated[-1]) if evaluated.size else None
    return {"run": str(run), "algo": config.get("algo", "?"), "seed": config.get("seed", "?"),
            "updates": int(cols["update"][-1]), "minutes": float(cols["wall_s"][-1] / 60.0),
            "first_at_threshold": first,
            "last_eval": None if last is None else {"update": int(cols["update"][last]),
                                                    "success": float(cols["eval_success"][last]),
                                                    "collisions": float(cols["eval_collisions"][last])}}


def format_first(summary: dict) -> str:
    """A ``run_summary``'s first evaluation at the threshold as "update, minutes", or "never"."""
    hit = summary["first_at_threshold"]
    return f"{hit['update']}, {hit['minutes']:.1f}" if hit else "never"


def summary_table(runs, threshold: float = 0.9) -> str:
    """A markdown table of ``run_summary`` for every run."""
    pct = f"{threshold:.0%}"
    lines = [f"| run | algo | seed | updates | minutes | first eval ≥ {pct} (update, min) | last eval: success, collisions |",
             "|---|---|---:|---:|---:|---|---|"]
    for run in runs:
        r = run_summary(run, threshold)
        first = format_first(r)
        last = (f"{r['last_eval']['success']:.0%}, {r['last_eval']['collisions']:.2f} (update {r['last_eval']['update']})"
                if r["last_eval"] else "none")
        name = Path(run).name if Path(run).suffix != ".csv" else Path(run).name.removesuffix("_metrics.csv")
        lines.append(f"| {name} | {r['algo']} | {r['seed']} | {r['updates']} | {r['minutes']:.1f} | {first} | {last} |")
    return "\n".join(lines)
