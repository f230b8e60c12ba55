#!/usr/bin/env bash
# One device call (BUDGET seconds of script time, default 540; run from the repository root on
# the device): XLA command-buffer variants of a learning iteration, then forward RL (4 seeds) and
# the IRL grid (exact and tempered weights, 4 seeds each: 8 programs in one) side by side with the
# fastest flags, each stopping at a time limit with a checkpoint. Light run directories (no
# checkpoints) come back as $OUT/swarm_rl.tar and $OUT/swarm_irl.tar; continue with
# benchmarks/device/resume.sh while the machine stays warm.
# Knobs: FLAGS (skip the variants), RL=0 (IRL only, all the memory), IRL_SWEEP (the IRL grid's
# --sweep arguments), IRL_SEEDS (default 4).
export PYTHONUNBUFFERED=1 JAX_COMPILATION_CACHE_DIR=$PWD/.jax_cache
BUDGET=${BUDGET:-540}
T0=$(date +%s)
nvidia-smi --query-gpu=name --format=csv,noheader | tee $OUT/gpu.txt
(python -m imarl_jax.demos swarm --num 50 --min-rotation 0.8 --seed 0 --out data/swarm_milling.npz --no-progress > $OUT/demos.log 2>&1) &
V1="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"
if [ -z "${FLAGS+set}" ]; then  # FLAGS=... skips the variants and uses those XLA flags
  for flags in "$V1" ""; do
    XLA_FLAGS="$flags" XLA_PYTHON_CLIENT_MEM_FRACTION=0.2 timeout 70 python benchmarks/iteration_cost.py --phases learn --seeds 4 --iterations 1000 2>&1 | tail -1 | tee -a $OUT/variants.jsonl
  done
  BEST=$(python benchmarks/device/best_flags.py)
else
  BEST=$FLAGS
fi
echo "$BEST" > .best_xla_flags
echo "best flags: '$BEST' after $(( $(date +%s) - T0 )) s"; wait
LEFT=$(( BUDGET - ($(date +%s) - T0) - 100 ))
O="--no-progress --set train.checkpoint_every=100000000 --set train.keep_checkpoints=1 --time-limit $LEFT"
RL=${RL:-1}; IRL_SWEEP=${IRL_SWEEP:-"--sweep gcl.weight_temperature=1,1000"}; IRL_FRAC=0.6; [ "$RL" = 0 ] && IRL_FRAC=0.9
[ "$RL" = 0 ] || (XLA_FLAGS="$BEST" XLA_PYTHON_CLIENT_MEM_FRACTION=0.3 timeout $(( LEFT + 90 )) python -m imarl_jax.train --config configs/swarm_rl.yaml --seeds 4 $O --out runs/swarm_rl > $OUT/rl.log 2>&1) &
XLA_FLAGS="$BEST" XLA_PYTHON_CLIENT_MEM_FRACTION=$IRL_FRAC timeout $(( LEFT + 90 )) python -m imarl_jax.train --config configs/swarm_irl.yaml --seeds ${IRL_SEEDS:-4} $IRL_SWEEP $O --out runs/swarm_irl > $OUT/irl.log 2>&1; wait
[ "$RL" = 0 ] || bash benchmarks/device/light.sh runs/swarm_rl swarm_rl; bash benchmarks/device/light.sh runs/swarm_irl swarm_irl
tail -3 $OUT/rl.log 2>/dev/null; tail -3 $OUT/irl.log; echo "total $(( $(date +%s) - T0 )) s"
