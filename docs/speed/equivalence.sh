#!/usr/bin/env bash
# Issue 11's success-equivalence check: the demo's recipe trained in fp32 and with bf16
# autocast, 3 training seeds each, 50 episodes per task on evaluation seed 12345 (never
# tuned on); the fp32 policies also evaluated with bf16 and int8 inference weights.
# Two runs at a time, one thread each. Usage: equivalence.sh train SEED PRECISION (no|bf16),
# then equivalence.sh eval SEED PRECISION [--policy-config KEY=VALUE ...].
set -euo pipefail
cd "$(dirname "$0")/../.." && . .venv/bin/activate
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
TASKS=button-press-topdown,door-open,drawer-close,reach,window-open
part=$1; seed=$2; precision=$3; shift 3; run=runs/equivalence/$precision-seed$seed
if [ "$part" = train ]; then
  [ -e data/metaworld-demo/window-open.hdf5 ] || skillquest collect metaworld --tasks $TASKS \
    --demos 50 --obs-keys obs_gt --out data/metaworld-demo --workers 1
  skillquest train --data data/metaworld-demo --tasks $TASKS --preset small --run $run \
    --resume --steps tokenizer=1000,prior=2000 --batch-size 128 --lr 1e-3 --warmup-steps 100 \
    --grad-clip 1.0 --checkpoint-every 500 --seed $seed --mixed-precision $precision
else
  skillquest eval --run $run --episodes 50 --seed 12345 --env-workers 0 "$@"
  if [ "$precision" = no ]; then
    for inference in bf16 int8; do
      skillquest eval --run $run --episodes 50 --seed 12345 --env-workers 0 \
        --inference-precision $inference "$@"
    done
  fi
fi
