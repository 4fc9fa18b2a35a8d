#!/usr/bin/env bash
# Cost curves by swarm size (docs/results/scale/README.md): env steps/s, simulator real-time
# factor, bridge decision p99, training samples/s at n = 8, 16, 32, 64, three repetitions each.
#   bash docs/results/scale/run.sh        (from the repository root; about 20 minutes here)
set -euo pipefail
python scripts/scale_curves.py --sizes 8,16,32,64 --repeats 3 --out docs/results/scale
