#!/usr/bin/env bash
# Issue 15, second part: the prior without dropout (the small preset's default from the
# tokenizer-3000 rung on), with a longer prior.
set -euo pipefail
cd "$(dirname "$0")/../.." && . .venv/bin/activate
. docs/ladder/hard_set.sh
mkdir -p $L/nodropout-prior-6000
[ -e $L/nodropout-prior-6000/tokenizer ] || cp -r runs/hard-compare/quest/tokenizer $L/nodropout-prior-6000/
skillquest train $RECIPE --run $L/nodropout-prior-6000 --resume --steps tokenizer=1000,prior=6000
skillquest eval --run $L/nodropout-prior-6000 $EVAL
