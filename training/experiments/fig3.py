"""Paper Fig. 3, sized for a 2-core CPU: learning curves of the six methods at delta_obs 3 m and 2 m.

Every run is ``consdecaf train`` (in-process, one thread) with the n = 7 CPU preset
(``--preset``, default ``presets/n7_rank.toml``) and a wall-clock budget per run; the runs go one after another, so
the machine is never oversubscribed. Writes ``runs/fig3/d<delta>/<algo>_s<seed>/`` and, in
``--results`` (default ``docs/results/fig3``): ``fig3.csv`` (best evaluation of every run) and
``fig3.png`` (evaluation return, final Hausdorff distance and success against wall clock, mean and min–max over seeds).

    python -m training.experiments.fig3 --budget-s 90 --seeds 0          # ~18 min
    python -m training.experiments.fig3 --budget-s 600 --seeds 0,1,2     # closer to the paper
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

PRESETS = Path(__file__).with_name("presets")
ALGOS = ("consmac", "consmac_no_ce", "tarmac", "tarmac_ce", "masia", "mappo")


def run_all(args) -> list[dict]:
    from training.config import config_from_dict, load_toml
    from training.train import train

    rows = []
    for delta in args.deltas:
        for algo in args.algos:
            for seed in args.seeds:
                out = Path(args.runs) / f"d{delta:g}" / f"{algo}_s{seed}"
                if (out / "policy.pt").exists() and not args.rerun:
                    print(f"skip {out} (done; --rerun to redo)", flush=True)
                else:
                    data = load_toml(PRESETS / f"{args.preset}.toml")
                    data.update(algo=algo, seed=seed, out=str(out), time_budget_s=args.budget_s)
                    data["env"]["delta_obs"] = delta
                    t0 = time.time()
                    best = train(config_from_dict(data), progress_bar=False,
                                 command=f"python -m training.experiments.fig3 (delta {delta:g}, {algo}, seed {seed})")
                    print(f"{out}: {time.time() - t0:.0f}s, best eval success {best.get('success_rate', 0):.2f}", flush=True)
                rows.append(summarise(out, algo, delta, seed))
    return rows


def summarise(out: Path, algo: str, delta: float, seed: int) -> dict:
    import torch

    data = torch.load(out / "checkpoint.pt", weights_only=True)
    best = data.get("best") or {}
    return {"delta_obs": delta, "algo": algo, "seed": seed, "updates": data["update"], "wall_s": round(data["wall_s"], 1),
            "best_update": best.get("update"), "eval_success": best.get("success_rate"),
            "eval_return": round(best["return"], 1) if best else None, "eval_collisions": best.get("collisions"),
            "eval_final_hd": round(best["final_hd"], 3) if best else None}


def write_results(rows: list[dict], args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from training.plots import PlotError, plot_curves

    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    with open(results / "fig3.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    fig, axes = plt.subplots(3, len(args.deltas), figsize=(6 * len(args.deltas), 11), squeeze=False)
    for col, delta in enumerate(args.deltas):
        runs = sorted(str(p) for p in (Path(args.runs) / f"d{delta:g}").iterdir() if (p / "metrics.csv").exists())
        for row, metric in enumerate(("eval_return", "eval_hd", "eval_success")):
            try:
                plot_curves(runs, "", metric=metric, x="wall_s", ax=axes[row][col],
                            title=f"n = 7, delta_obs = {delta:g} m ({args.budget_s:g} s per run)")
            except PlotError as exc:
                axes[row][col].set_title(str(exc), fontsize=8)
    fig.tight_layout()
    fig.savefig(results / "fig3.png", dpi=110)
    plt.close(fig)
    print(f"wrote {results / 'fig3.csv'} and {results / 'fig3.png'}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget-s", type=float, default=90.0, help="wall-clock seconds per run (default 90)")
    parser.add_argument("--preset", default="n7_rank", help="preset under training/experiments/presets (default n7_rank)")
    parser.add_argument("--seeds", type=lambda t: [int(s) for s in t.split(",")], default=[0], help="e.g. 0,1,2")
    parser.add_argument("--deltas", type=lambda t: [float(s) for s in t.split(",")], default=[3.0, 2.0])
    parser.add_argument("--algos", type=lambda t: t.split(","), default=list(ALGOS))
    parser.add_argument("--runs", default="runs/fig3", help="run directories (default runs/fig3)")
    parser.add_argument("--results", default="docs/results/fig3", help="where fig3.csv and fig3.png go")
    parser.add_argument("--rerun", action="store_true", help="redo runs that already finished")
    parser.add_argument("--plot-only", action="store_true", help="only summarise existing runs")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    if args.plot_only:
        rows = [summarise(Path(args.runs) / f"d{d:g}" / f"{a}_s{s}", a, d, s)
                for d in args.deltas for a in args.algos for s in args.seeds
                if (Path(args.runs) / f"d{d:g}" / f"{a}_s{s}" / "checkpoint.pt").exists()]
    else:
        rows = run_all(args)
    write_results(rows, args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
