# Sourced by the ladder scripts: the hard set, the run folder and the compare recipe.
HARD=bin-picking,pick-out-of-hole,peg-unplug-side,push-back,coffee-pull,handle-pull-side,soccer,stick-push,push-wall,sweep
L=runs/ladder
EVAL="--episodes 50 --seed 12345"
OPTS="--tasks $HARD --preset small --batch-size 128 --lr 1e-3 --warmup-steps 100 --grad-clip 1.0 --checkpoint-every 500"
RECIPE="--data data/metaworld-hard $OPTS"
