#!/usr/bin/env bash
# Issue 15, rung 0: reproduce the QueST/ACT gap on a hard set of ten ML45 training tasks.
set -euo pipefail
cd "$(dirname "$0")/../.." && . .venv/bin/activate
. docs/ladder/hard_set.sh
skillquest collect metaworld --tasks $HARD --demos 50 --obs-keys obs_gt --out data/metaworld-hard --workers 1
skillquest compare --policies quest,act --data data/metaworld-hard --tasks $HARD \
    --run runs/hard-compare --preset small --steps tokenizer=1000,prior=2000,train=3000 \
    --batch-size 128 --lr 1e-3 --warmup-steps 100 --grad-clip 1.0 --checkpoint-every 500 \
    --episodes 50 --eval-seed 12345 --resume
