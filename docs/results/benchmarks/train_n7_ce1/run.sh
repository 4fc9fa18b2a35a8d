#!/usr/bin/env bash
# ConsMAC's training throughput on the shipped recipe, before and after the cheaper update:
# `consdecaf bench train` on presets/n7_ce1.toml, one thread, ConsMAC against plain MAPPO in the
# same run (3 rounds each, medians), the commit before and this tree taken in turn RUNS times.
# Writes before_<i>.json, after_<i>.json and summary.md into OUT (default: beside this script).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
root=$(git -C "$here" rev-parse --show-toplevel)
before=${BEFORE:-4928287}   # main before the cheaper update; it gets this tree's bench (--repeats)
runs=${RUNS:-3}
out=$(mkdir -p "${OUT:-$here}" && cd "${OUT:-$here}" && pwd)
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
git -C "$root" archive "$before" | tar -x -C "$tmp"
cp "$root/training/bench_train.py" "$tmp/training/"
cp "$root/consdecaf/commands/bench.py" "$tmp/consdecaf/commands/"
bench=(-m consdecaf.cli bench train --config training/experiments/presets/n7_ce1.toml --algo consmac
       --updates 2 --repeats 3 --threads 1 --json)
for i in $(seq 1 "$runs"); do
  (cd "$tmp" && PYTHONPATH="$tmp" python "${bench[@]}") > "$out/before_$i.json"
  (cd "$root" && PYTHONPATH="$root" python "${bench[@]}") > "$out/after_$i.json"
done
python - "$out" "$runs" <<'PY' > "$out/summary.md"
import json, statistics, sys
here, runs = sys.argv[1], int(sys.argv[2])
keys = ("rollout_s_per_update", "update_s_per_update", "agent_samples_per_s", "ratio_vs_mappo", "update_cost_vs_mappo")
print("| code | algo | rollout s | update s | agent-samples/s | vs MAPPO (same round) | update cost vs MAPPO |")
print("|---|---|---:|---:|---:|---:|---:|")
for side in ("before", "after"):
    rows = [json.load(open(f"{here}/{side}_{i}.json")) for i in range(1, runs + 1)]
    for a, algo in enumerate(r["algo"] for r in rows[0]):
        rounds = [x for run in rows for x in run[a]["rounds"]]
        m = {k: statistics.median(x[k] for x in rounds) for k in keys}
        lo, hi = min(x["ratio_vs_mappo"] for x in rounds), max(x["ratio_vs_mappo"] for x in rounds)
        print(f"| {side} | {algo} | {m['rollout_s_per_update']:.2f} | {m['update_s_per_update']:.2f} | "
              f"{m['agent_samples_per_s']:,.0f} | {m['ratio_vs_mappo']:.2f}x ({lo:.2f}-{hi:.2f}) | "
              f"{m['update_cost_vs_mappo']:.2f}x |")
print(f"\nmedians over {runs} runs x 3 rounds per side")
PY
cat "$out/summary.md"
