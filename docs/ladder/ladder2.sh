#!/usr/bin/env bash
# Issue 15, second part: the prior without dropout (the small preset's default from the
# tokenizer-3000 rung on), with a longer prior.
set -euo pipefail
cd "$(dirname "$0")/../.." && . .venv/bin/activate
HARD=bin-picking,pick-out-of-hole,peg-unplug-side,push-back,coffee-pull,handle-pull-side,soccer,stick-push,push-wall,sweep
L=runs/ladder
EVAL="--episodes 50 --seed 12345"
RECIPE="--data data/metaworld-hard --tasks $HARD --preset small --batch-size 128 --lr 1e-3 --warmup-steps 100 --grad-clip 1.0 --checkpoint-every 500"
mkdir -p $L/nodropout-prior-6000
[ -e $L/nodropout-prior-6000/tokenizer ] || cp -r runs/hard-compare/quest/tokenizer $L/nodropout-prior-6000/
skillquest train $RECIPE --run $L/nodropout-prior-6000 --resume --steps tokenizer=1000,prior=6000
skillquest eval --run $L/nodropout-prior-6000 $EVAL
