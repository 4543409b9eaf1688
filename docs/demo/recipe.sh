#!/usr/bin/env bash
# Issue 11's demo check: `skillquest demo` with D demos per task, training seeds 0, 1, 2 one
# after the other (both cores), evaluated on 50 episodes per task of evaluation seed 12345
# (never tuned on). Usage: recipe.sh DEMOS [SEED ...]. The wall time of each whole demo
# command goes to runs/demo-recipe/demos$DEMOS/times.txt (seed 0's includes the collection).
set -euo pipefail
cd "$(dirname "$0")/../.." && . .venv/bin/activate
demos=$1; shift; seeds=${*:-0 1 2}; out=runs/demo-recipe/demos$demos; mkdir -p $out
for seed in $seeds; do
  start=$(date +%s)
  skillquest demo --demos $demos --data data/metaworld-demo$demos --out $out/seed$seed \
    --seed $seed --eval-seed 12345
  echo "seed $seed $(( $(date +%s) - start )) s" >> $out/times.txt
done
