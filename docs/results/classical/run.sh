#!/usr/bin/env bash
# The classical controller's numbers in docs/results/classical/README.md, every one from this file:
#   bash docs/results/classical/run.sh        (from the repository root; about 5 minutes on one core)
set -euo pipefail
out=docs/results/classical
ce1=consdecaf/policies/consmac_n7_ce1.pt
bundled=consdecaf/policies/student_spawn_5to8.pt
for guard in 0 0.4; do   # consmac_n7_ce1's scenario: 7 drones, delta_obs 2 m, 200 steps, no lag
  consdecaf eval classical:env=$ce1 --episodes 200 --guard $guard --json > $out/ce1_guard$guard.json
done
for n in 5 6 7 8; do      # the bundled student's scenario (lag 0.15 s, delta_obs 3 m), same episodes as its eval
  for guard in 0 0.4; do
    consdecaf eval classical:env=$bundled --agents $n --episodes 200 --guard $guard --json > $out/bundled_n${n}_guard$guard.json
  done
  consdecaf eval $bundled --agents $n --episodes 200 --json > $out/student_n${n}.json
done
for n in 2 3 4 10 12 14 16; do  # other sizes (rings), the default scenario with 16 slots, behind the guard
  consdecaf eval classical --agents $n --episodes 50 --guard 0.4 --json > $out/default_n${n}_guard0.4.json
done
consdecaf experiment table2 --metrics none --policy classical --episodes 50 --out $out/table2
consdecaf experiment table2 --metrics none --policy classical --episodes 50 --guard 0.4 --out $out/table2_guard
# drop-outs 8 -> 5 (Fig. 5's experiment), beside the bundled student on the same episodes, guarded
consdecaf experiment adaptive --policy classical=classical:env=$bundled --policy bundled=bundled --episodes 200 \
  --guard 0.4 --out $out/adaptive
