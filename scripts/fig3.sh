#!/usr/bin/env bash
# Paper Fig. 3 at CPU size: six methods, n = 7, delta_obs 3 m and 2 m (see training/experiments/fig3.py).
# Default: 90 s per run, one seed (~18 min on one core). Pass e.g. --budget-s 600 --seeds 0,1,2 for more.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python -m training.experiments.fig3 "$@"
