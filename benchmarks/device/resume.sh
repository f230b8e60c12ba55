#!/usr/bin/env bash
# Continue the runs of evidence.sh (same warm machine) for BUDGET seconds (default 540), then
# bring the light run directories back again. Args: run directories (default runs/swarm_rl
# runs/swarm_irl); each gets its share of the GPU memory.
export PYTHONUNBUFFERED=1 JAX_COMPILATION_CACHE_DIR=$PWD/.jax_cache
BUDGET=${BUDGET:-540}
T0=$(date +%s)
RUNS=${@:-runs/swarm_rl runs/swarm_irl}
FLAGS=$(cat .best_xla_flags 2>/dev/null)
LEFT=$(( BUDGET - 100 ))
n=0; for r in $RUNS; do n=$((n+1)); done
for r in $RUNS; do
  frac=0.3; [[ $r == *irl* ]] && frac=0.6; [ $n = 1 ] && frac=0.9
  (XLA_FLAGS="$FLAGS" XLA_PYTHON_CLIENT_MEM_FRACTION=$frac timeout $(( LEFT + 90 )) python -m imarl_jax.train --resume $r \
     --no-progress --time-limit $LEFT > $OUT/$(basename $r).log 2>&1) &
done; wait
for r in $RUNS; do bash benchmarks/device/light.sh $r $(basename $r); tail -2 $OUT/$(basename $r).log; done
echo "total $(( $(date +%s) - T0 )) s"
