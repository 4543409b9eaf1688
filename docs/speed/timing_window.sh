#!/usr/bin/env bash
# Issue 11 timings, run on an otherwise idle machine (nothing else on the cores), 2 threads.
# AUTHORS_DIR: a checkout of pairlab/QueST with its own venv (.venv: torch,
# vector-quantize-pytorch==1.14.24, positional-encodings==6.0.3, einops==0.8.0).
set -euo pipefail
cd "$(dirname "$0")/../.." && . .venv/bin/activate
A=${AUTHORS_DIR:-/work/authors}
D=docs/speed
python -W ignore benchmarks/inference_vs_authors.py --authors-python $A/.venv/bin/python \
  --authors-src $A --threads 2 --rounds 2 > $D/inference_vs_authors.json
python -W ignore benchmarks/eval_speed.py --run runs/ladder/prior-nodropout \
  --tasks bin-picking,push-back,coffee-pull,stick-push,push-wall --episodes 10 \
  --max-steps 150 --repeats 2 > $D/eval_speed.json
python -W ignore benchmarks/training_vs_authors.py --authors-python $A/.venv/bin/python \
  --authors-src $A --threads 2 --rounds 2 > $D/training_vs_authors.json
for b in 128 256 512; do
  python -W ignore benchmarks/core_speed.py --preset small --batch $b --train-only --steps 10 \
    > $D/train_small_b$b.json
done
