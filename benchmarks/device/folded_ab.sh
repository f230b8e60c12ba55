#!/bin/bash
# Issue 3: networks.folded_bias against the plain network on one card, in one call (about 400 s on a
# fresh machine: give the call 500 s and do not pipe it through `tail`, which shows nothing if it is cut):
# one policy update alone (benchmarks/update_cost.py: training's `update` and `fixed_batch`) and
# forward-RL training throughput at 1 and 32 environments per iteration (train_throughput.py).
#   bash benchmarks/device/folded_ab.sh        # JSON lines in $OUT/folded_ab.jsonl
#   ENVS=32 bash benchmarks/device/folded_ab.sh   # 32 environments per iteration only
set -u
nvidia-smi --query-gpu=name --format=csv,noheader
export JAX_COMPILATION_CACHE_DIR=$PWD/.jax_cache
for folded in false true; do
  S="--set networks.folded_bias=$folded"
  timeout 150 python benchmarks/update_cost.py --updates 4000 --variants update fixed_batch $S \
      --set replay.capacity=32768 --set replay.start_size=8192 2>&1 | grep '^{' \
      | sed "s/^{/{\"folded_bias\": $folded, /" | tee -a "$OUT/folded_ab.jsonl"
  for envs in ${ENVS:-1 32}; do
    timeout 120 python benchmarks/train_throughput.py --cases forward_rl --seeds 1 --iterations 2000 \
        --set train.num_envs=$envs $S 2>&1 | grep '^{' \
        | sed "s/^{/{\"folded_bias\": $folded, /" | tee -a "$OUT/folded_ab.jsonl"
  done
done
