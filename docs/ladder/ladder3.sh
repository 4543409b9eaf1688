#!/usr/bin/env bash
# Issue 15, third part. (a) Seen layouts: the authors evaluate MetaWorld on the layouts their
# demos came from; evaluation seed 0 gives the collection's layouts (episode e = attempt e).
# (b) Data per task: 100 demos per task (the paper's count) for QueST and ACT.
set -euo pipefail
cd "$(dirname "$0")/../.." && . .venv/bin/activate
. docs/ladder/hard_set.sh
part=${1:-seen}
if [ "$part" = seen ]; then
  skillquest eval --run $L/nodropout-prior-6000 --episodes 50 --seed 0
  skillquest eval --run runs/hard-compare/act --episodes 50 --seed 0
  skillquest eval --run runs/hard-compare/quest --episodes 50 --seed 0
fi
if [ "$part" = demos100 ]; then
  skillquest collect metaworld --tasks $HARD --demos 100 --obs-keys obs_gt --out data/metaworld-hard100 --workers 1 --successful-only
  RECIPE="--data data/metaworld-hard100 $OPTS"
  skillquest train $RECIPE --policy quest --run $L/demos100-quest --resume --steps tokenizer=1000,prior=2000
  skillquest eval --run $L/demos100-quest --episodes 50 --seed 12345
  skillquest train $RECIPE --policy act --run $L/demos100-act --resume --steps train=3000
  skillquest eval --run $L/demos100-act --episodes 50 --seed 12345
fi
if [ "$part" = authors ]; then
  # Rung 5: the authors' SkillVAE/SkillGPT (their checkout and venv, AUTHORS_DIR) trained and
  # evaluated by our pipeline with the same recipe (benchmarks/authors_reference.py).
  A=${AUTHORS_DIR:-/work/authors}
  $A/.venv/bin/python -W ignore benchmarks/authors_reference.py --authors-src $A \
    --data data/metaworld-hard --tasks $HARD --out $L/authors-modules --steps tokenizer=1000,prior=2000
fi
if [ "$part" = sampling ]; then
  # Inference only, on the best policy so far: less sampling noise in the skill tokens.
  for setting in greedy=true temperature=0.5 top_k=2; do
    skillquest eval --run $L/nodropout-prior-6000 --episodes 50 --seed 12345 --policy-config $setting
  done
fi
if [ "$part" = act-long ]; then
  # ACT at the budget of QueST's best rung (1,000 + 6,000 steps: ~2.3x ACT's 3,000 in time).
  skillquest train $RECIPE --policy act --run $L/act-7000 --resume --steps train=7000
  skillquest eval --run $L/act-7000 --episodes 50 --seed 12345 --env-workers 0
fi
