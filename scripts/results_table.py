"""The results tables of docs/results/training_30min_n7/README.md (stops 18 and 19) from the files kept beside
them: per run NAME, ``DIR/NAME_metrics.csv`` (``consdecaf train``) and
``DIR/NAME_eval{,200,200_guard}.json`` (``consdecaf eval [--episodes 200] [--guard 0.4] --json``).

    python scripts/results_table.py docs/results/training_30min_n7/s18 consmac_map_s0 consmac_map_s1 ...
    python scripts/results_table.py docs/results/training_30min_n7/s19 consmac_rp08_s0 mappo_rp08_s0 ...

``--brief``: only the 200-episode evaluation (``NAME_eval200.json``), as the tables of
docs/results/learned_only/ and docs/results/large_swarms/:

    python scripts/results_table.py --brief docs/results/learned_only mappo_s0 mappo_s1 mappo_s2 ...
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from training.plots import format_first, run_summary


def row(folder: Path, name: str) -> str:
    e50, e200 = (json.loads((folder / f"{name}_eval{s}.json").read_text()) for s in ("", "200"))
    guard_file = folder / f"{name}_eval200_guard.json"
    guard = json.loads(guard_file.read_text()) if guard_file.is_file() else None
    s = run_summary(folder / f"{name}_metrics.csv")
    first = format_first(s)
    g = f"{guard['success_rate']:.1%} / {guard['collisions']:.3f}" if guard else "–"
    return (f"| {name} | {s['updates']:,} | {first} | {e50['success_rate']:.0%} / {e200['success_rate']:.1%} | "
            f"{e50['collisions']:.2f} / {e200['collisions']:.3f} | {e200['time_to_form_s']:.1f} | "
            f"{e200['distance_per_agent_m']:.1f} | {g} |")


def brief_row(folder: Path, name: str) -> str:
    e200 = json.loads((folder / f"{name}_eval200.json").read_text())
    s = run_summary(folder / f"{name}_metrics.csv")
    return (f"| {name} | {s['updates']:,} | {format_first(s)} | {e200['success_rate']:.1%} | "
            f"{e200['collisions']:.3f} | {e200['time_to_form_s']:.2f} | {e200['distance_per_agent_m']:.2f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path)
    parser.add_argument("names", nargs="+")
    parser.add_argument("--brief", action="store_true", help="only the 200-episode evaluation")
    args = parser.parse_args()
    if args.brief:
        print("| run | updates | first eval ≥ 90 % (update, min) | success (200 ep.) | contacts / ep. "
              "| time to form (s) | m per drone |")
        print("|---|---:|---|---:|---:|---:|---:|")
        for name in args.names:
            print(brief_row(args.folder, name))
        return
    print("| run (30 min) | updates | first eval ≥ 90 % (update, min) | success, 50 / 200 | contacts per episode, 50 / 200 "
          "| time to form (s, 200) | distance per drone (m, 200) | guard 0.4 m, 200: success / contacts |")
    print("|---|---:|---|---:|---:|---:|---:|---:|")
    for name in args.names:
        print(row(args.folder, name))


if __name__ == "__main__":
    main()
