#!/usr/bin/env bash
# The safety measurements of docs/safety.md: the default mission at --speedup 5 in lockstep on the
# machine as it is, beside two CPU-hog processes, and free-running at a speed-up it cannot keep.
# Usage: bash docs/results/safety/run.sh   (from the repository root; about 10 minutes on 2 cores)
set -euo pipefail
out=docs/results/safety
fly() { consdecaf fly --speedup 5 --quiet --base-port 15580 --client-port 15540 "$@"; }
fly --out $out/lockstep > $out/lockstep.txt
python -c "while True: pass" & h1=$!; python -c "while True: pass" & h2=$!
trap 'kill $h1 $h2 2>/dev/null || true' EXIT
fly --out $out/lockstep_hog > $out/lockstep_hog.txt
fly --realtime --force --out $out/realtime_hog > $out/realtime_hog.txt || true   # exits 1: every drone held
kill $h1 $h2
rm -f $out/*/drone*.jsonl $out/*/drone*.tlog   # per-drone logs stay out of the repository
