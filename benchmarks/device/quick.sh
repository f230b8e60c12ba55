#!/usr/bin/env bash
# The smallest useful device call (about 3 minutes; run from the repository root, no wheels
# needed), for a session with little device time left: the swarm IRL learning iteration in a
# 2,000- and a 500-iteration call with the default XLA flags (session 5, H200: 1.0 against
# 0.23 ms before session 7's block change), then the forward RL one. Ten demonstrations instead of
# 50: an iteration's cost does not depend on their number (only a reward update's does).
# JSON lines land in $OUT/quick.jsonl.
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv,noheader | tee $OUT/gpu.txt
S="--set gcl.demos=/tmp/demos10.npz --set gcl.demo_episodes=10"
for n in 2000 500; do
  XLA_FLAGS="" timeout 80 python benchmarks/iteration_cost.py --config configs/swarm_irl.yaml --phases learn \
    --seeds 1 --iterations $n $S 2>>$OUT/err.txt | tee -a $OUT/quick.jsonl
done
XLA_FLAGS="" timeout 60 python benchmarks/iteration_cost.py --phases learn --seeds 1 --iterations 2000 \
  2>>$OUT/err.txt | tee -a $OUT/quick.jsonl
