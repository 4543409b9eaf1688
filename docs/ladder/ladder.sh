#!/usr/bin/env bash
# Issue 15: the diagnostic ladder on the hard set (rung 0: docs/ladder/rung0_hard_set.sh).
# Every variant: 50 episodes per task, evaluation seed 12345 (the demos are from seed 0).
set -euo pipefail
cd "$(dirname "$0")/../.." && . .venv/bin/activate
. docs/ladder/hard_set.sh
base=runs/hard-compare/quest  # rung 0's QueST: tokenizer 1000 + prior 2000 steps
# Inference: replan more often.
for h in 4 2; do skillquest eval --run $base $EVAL --policy-config execution_horizon=$h; done
variant() {  # name, tokenizer steps to reuse from $base (or "new"), then train options
  name=$1; reuse=$2; shift 2
  mkdir -p $L/$name
  if [ "$reuse" = reuse ] && [ ! -e $L/$name/tokenizer ]; then cp -r $base/tokenizer $L/$name/; fi
  skillquest train $RECIPE --run $L/$name --resume "$@"
  skillquest eval --run $L/$name $EVAL
}
variant prior-nodropout reuse --steps tokenizer=1000,prior=2000 --policy-config attn_dropout=0 --policy-config embed_dropout=0
variant prior-6000 reuse --steps tokenizer=1000,prior=6000
variant tokenizer-3000 new --steps tokenizer=3000,prior=2000
variant codebook-256 new --steps tokenizer=1000,prior=2000 --policy-config tokenizer.codebook_size=256
