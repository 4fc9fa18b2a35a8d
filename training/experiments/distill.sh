#!/usr/bin/env bash
# Cons-DecAF student (paper Algorithm 1, lines 16-21) from the teachers of teachers.sh and the
# 30-minute n = 7 run, then the adaptive experiment (Fig. 5). Results in docs/results/.
set -euo pipefail
cd "$(dirname "$0")/../.."
mkdir -p runs/distill docs/results
consdecaf distill runs/teachers/consmac_n5/policy.pt runs/teachers/consmac_n6/policy.pt \
  runs/n7_rank_consmac/policy.pt runs/teachers/consmac_n8/policy.pt \
  --out runs/distill/consdecaf_student.pt --eval-episodes 50 --json > docs/results/archive/distill_teachers_never_form/distill.json
consdecaf experiment adaptive --consdecaf runs/distill/consdecaf_student.pt --episodes 100 --out docs/results
