"""Cost curves by swarm size: env steps/s, simulator real-time factor, bridge decision p99 and
training samples/s for n = 8, 16, 32, 64, each from the benchmark that measures it alone
(``training.bench``, ``sitl_sim.bench``, ``bridge.bench``, ``training.bench_train``), short runs,
``--repeats`` of each (medians, with the load average when each ran).

    python scripts/scale_curves.py --out docs/results/scale        (docs/results/scale/run.sh)

Writes ``scale.json`` (every repetition), ``scale.md`` (the table) and ``scale.png`` (one plot).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
from pathlib import Path

import torch


def load() -> float:
    return round(os.getloadavg()[0], 2)


def env_rate(n: int, seconds: float, num_envs: int) -> dict:
    """``consdecaf bench env``'s eager measurement: FormationEnv with n agents, random actions."""
    from training.bench import _ours, _rate

    step = _ours(num_envs, n, compile=False)
    return {"env_steps_s": _rate(step, num_envs, seconds, 0), "load": load()}


def sim_rtf(n: int, seconds: float) -> dict:
    """``consdecaf bench sim``'s full layer: n hovering drones streaming MAVLink to a reader."""
    from sitl_sim.bench import measure_sim

    row = measure_sim(n, seconds, repeats=1)
    return {"rtf_mavlink": row["rtf_mavlink"], "rtf_raw_pybullet": row["rtf_raw_pybullet"], "load": load()}


def bridge_p99(n: int, seconds: float, speedup: float, policy: str) -> dict:
    """``consdecaf bench fly``: n drones flown by one bridge process, free-running at ``speedup``."""
    from bridge.bench import measure_fly
    from sitl_sim.testing import free_port_bases

    base, client = free_port_bases(n)
    row = measure_fly(policy, n, speedup, seconds, base, client)
    return {"p99_ms": row["p99_ms"], "p50_ms": row["p50_ms"], "missed_deadlines": row["missed_deadlines"],
            "decisions": row["decisions"], "deadline_ms": row["deadline_ms"], "load": load()}


def train_rate(n: int, algo: str, num_envs: int, episode_length: int) -> dict:
    """``consdecaf bench train``: agent-samples/s of one rollout + update (hidden and message 64)."""
    from training.bench_train import measure

    config = {"num_envs": num_envs, "epochs": 5, "minibatches": 4,
              "model": {"hidden": 64, "message_size": 64},
              "env": {"n_max": max(8, n), "agents": [n, n], "episode_length": episode_length}}
    row = measure(algo, n, num_envs, 64, 64, updates=1, threads=1, config=config)
    return {"agent_samples_s": row["agent_samples_per_s"], "load": load()}


MEASURES = {  # key, unit, what the median is taken of
    "env": ("env_steps_s", "env-steps/s (64 envs)"),
    "sim": ("rtf_mavlink", "simulator real-time factor (MAVLink)"),
    "bridge": ("p99_ms", "bridge decision p99 (ms)"),
    "train_consmac": ("agent_samples_s", "training agent-samples/s, ConsMAC"),
    "train_mappo": ("agent_samples_s", "training agent-samples/s, MAPPO"),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="8,16,32,64")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--only", default=",".join(MEASURES), help="comma-separated: " + ", ".join(MEASURES))
    parser.add_argument("--env-seconds", type=float, default=1.0)
    parser.add_argument("--sim-seconds", type=float, default=2.0, help="simulated seconds per run")
    parser.add_argument("--fly-seconds", type=float, default=3.0, help="vehicle seconds of formation flight")
    parser.add_argument("--fly-speedup", type=float, default=1.0)
    parser.add_argument("--fly-policy", default="classical", help="any n: the classical controller")
    parser.add_argument("--out", default="docs/results/scale")
    parser.add_argument("--replot", action="store_true", help="only rewrite scale.md and scale.png from scale.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    sizes = [int(s) for s in args.sizes.split(",")]
    only = [k for k in args.only.split(",") if k]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = {
        "env": lambda n: env_rate(n, args.env_seconds, 64),
        "sim": lambda n: sim_rtf(n, args.sim_seconds),
        "bridge": lambda n: bridge_p99(n, args.fly_seconds, args.fly_speedup, args.fly_policy),
        "train_consmac": lambda n: train_rate(n, "consmac", 8, 20),
        "train_mappo": lambda n: train_rate(n, "mappo", 8, 20),
    }
    path = out / "scale.json"
    data = json.loads(path.read_text()) if path.exists() else {}
    for what in ([] if args.replot else only):
        data[what] = {}
        for n in sizes:
            reps = []
            for _ in range(args.repeats):  # interleaving sizes would mix loads; repeat in place
                reps.append(runs[what](n))
                print(what, n, reps[-1], flush=True)
            key = MEASURES[what][0]
            data[what][str(n)] = {"median": statistics.median(r[key] for r in reps), "runs": reps}
        path.write_text(json.dumps(data, indent=2) + "\n")
    if not args.replot:
        data["settings"] = vars(args)
        path.write_text(json.dumps(data, indent=2) + "\n")
    write_table(data, sizes, out / "scale.md")
    write_plot(data, sizes, out / "scale.png")


def write_table(data: dict, sizes: list[int], path: Path) -> None:
    lines = ["| measure | " + " | ".join(f"n = {n}" for n in sizes) + " | load average during runs |",
             "|---|" + "---:|" * len(sizes) + "---|"]
    for what, (key, label) in MEASURES.items():
        if what not in data:
            continue
        cells, loads = [], []
        for n in sizes:
            row = data[what].get(str(n))
            if row is None:
                cells.append("–")
                continue
            v = row["median"]
            cells.append(f"{v:,.0f}" if v >= 100 else f"{v:.2f}")
            loads += [r["load"] for r in row["runs"]]
        if what == "bridge":  # p99 is of the decisions made: say how many, and how many periods were missed
            runs = [data[what][str(n)]["runs"] for n in sizes if str(n) in data[what]]
            label += " [decisions made / missed deadlines, medians]"
            cells = [f"{c} [{statistics.median(r['decisions'] for r in rs):g} / "
                     f"{statistics.median(r['missed_deadlines'] for r in rs):g}]" for c, rs in zip(cells, runs)]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {min(loads):.1f}-{max(loads):.1f} |")
    path.write_text("\n".join(lines) + "\n")


def write_plot(data: dict, sizes: list[int], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [k for k in ("env", "sim", "bridge", "train_consmac") if k in data]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), squeeze=False)
    for ax, what in zip(axes[0], panels):
        for series in ([what, "train_mappo"] if what == "train_consmac" and "train_mappo" in data else [what]):
            key, label = MEASURES[series]
            ns = [n for n in sizes if str(n) in data[series]]
            med = [data[series][str(n)]["median"] for n in ns]
            lo = [min(r[key] for r in data[series][str(n)]["runs"]) for n in ns]
            hi = [max(r[key] for r in data[series][str(n)]["runs"]) for n in ns]
            ax.errorbar(ns, med, yerr=[[m - a for m, a in zip(med, lo)], [b - m for m, b in zip(med, hi)]],
                        marker="o", capsize=3, label=series.replace("train_", ""))
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xticks(sizes, [str(n) for n in sizes])
        ax.set_xlabel("drones n")
        ax.set_title(MEASURES[what][1].replace(", ConsMAC", ""), fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        if what == "bridge":  # the p99 is of the decisions made; how many periods were missed beside it
            for n in [n for n in sizes if str(n) in data[what]]:
                missed = statistics.median(r["missed_deadlines"] for r in data[what][str(n)]["runs"])
                ax.annotate(f"{missed:g} missed", (n, data[what][str(n)]["median"]), textcoords="offset points",
                            xytext=(0, 8), ha="center", fontsize=7)
            ax.axhline(1e3 * 0.1 / float(data.get("settings", {}).get("fly_speedup", 1.0)), color="grey",
                       ls="--", lw=1, label="one control period")
        if what in ("bridge", "train_consmac"):
            ax.legend(fontsize=8)
    fig.suptitle("Cost by swarm size (medians, bars: min-max of the repetitions; 2 shared cores)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
