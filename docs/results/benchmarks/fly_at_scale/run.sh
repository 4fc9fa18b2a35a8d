#!/bin/bash
# BEFORE: a checkout of the commit before batched decisions (4e42a5b), for the "before" rows
: "${BEFORE:?set BEFORE to a checkout of 4e42a5b}"
cd "$(dirname "$0")/../../../.."   # the repository root (the "main" rows: the same commands on the commit before)
for i in 1 2 3; do
  echo "=== run $i $(date +%T) $(cat /proc/loadavg)"
  echo "--- main 8,32 @5x"
  (cd "$BEFORE" && PYTHONPATH="$BEFORE" timeout 400 python -m consdecaf.cli bench fly --drones 8,32 --speedup 5 --json --base-port 41580 --client-port 41000 2>&1 | tail -40)
  echo "--- branch 8,32 @5x both  $(cat /proc/loadavg)"
  timeout 500 python -m consdecaf.cli bench fly --drones 8,32 --speedup 5 --schedule both --json --base-port 42580 --client-port 42000 2>&1 | tail -120
  echo "--- main 64 @1x 5s $(cat /proc/loadavg)"
  (cd "$BEFORE" && PYTHONPATH="$BEFORE" timeout 400 python -m consdecaf.cli bench fly --drones 64 --speedup 1 --seconds 5 --json --base-port 43580 --client-port 43000 2>&1 | tail -40)
  echo "--- branch 64 @1x 5s both $(cat /proc/loadavg)"
  timeout 500 python -m consdecaf.cli bench fly --drones 64 --speedup 1 --seconds 5 --schedule both --json --base-port 44580 --client-port 44000 2>&1 | tail -120
done
echo "=== classical $(date +%T) $(cat /proc/loadavg)"
timeout 500 python -m consdecaf.cli bench fly --drones 32 --speedup 5 --policy classical --schedule both --json --base-port 45580 --client-port 45000 2>&1 | tail -120
timeout 500 python -m consdecaf.cli bench fly --drones 64 --speedup 1 --seconds 5 --policy classical --schedule both --json --base-port 46580 --client-port 46000 2>&1 | tail -120
echo "=== done $(date +%T)"
