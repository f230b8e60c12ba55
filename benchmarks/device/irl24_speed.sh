#!/bin/bash
# Issue 3/4, session 57: the 24-neighbour IRL ran 5x slower than in sessions 52 and 54 (70 s per
# 50k steps per seed, 4 seeds, H100, against 12-14.5 s on an H200). Those runs had the plain
# network; this one the folded bias, default since session 54 and never timed at 24 neighbours on a
# card. Training throughput of configs/swarm_irl_24_neighbours.yaml, 4 vmapped seeds, one
# environment per iteration, folded then plain, then plain again (the first run pays the compile
# cache's warm-up). Give the call 560 s; each run gets at most 170 s (a fresh card's first compile).
# With the time left, hlo_copies.py on the folded program (compile only): per-iteration copies, which a
# replay-sized one would explain, and XLA's memory (CPU: 15.8 GB of state and 4.5 GB of temporaries).
#   bash benchmarks/device/irl24_speed.sh      # JSON lines in $OUT/irl24_speed.jsonl
set -u
nvidia-smi --query-gpu=name --format=csv,noheader
export JAX_COMPILATION_CACHE_DIR=$PWD/.jax_cache
T0=$(date +%s); B=${BUDGET:-540}
left() { echo $(( B - ($(date +%s) - T0) )); }
python -c "from imarl_jax import config as c, runner; runner.ensure_demos(c.load_config('configs/swarm_irl_24_neighbours.yaml', []))" 2>&1 | tail -n 1
for folded in true false true; do
  t=$(( $(left) < 175 ? $(left) - 5 : 170 )); [ "$t" -gt 40 ] || break
  timeout "$t" python benchmarks/train_throughput.py --config configs/swarm_irl_24_neighbours.yaml --seeds ${SEEDS:-4} \
      --iterations 2000 --set networks.folded_bias=$folded > /tmp/speed.log 2>&1 \
      || echo "folded_bias=$folded: exit $? after $(( $(date +%s) - T0 )) s (124: its timeout of $t s)"
  grep '^{' /tmp/speed.log | sed "s/^{/{\"folded_bias\": $folded, /" | tee -a "$OUT/irl24_speed.jsonl"
  echo "t=$(( $(date +%s) - T0 ))"
done
t=$(( $(left) - 5 ))
[ "$t" -gt 60 ] && timeout "$t" python benchmarks/hlo_copies.py --config configs/swarm_irl_24_neighbours.yaml --seeds ${SEEDS:-4} \
    --top 8 2>&1 | grep '^{' | tee -a "$OUT/irl24_speed.jsonl"
echo "t=$(( $(date +%s) - T0 ))"
