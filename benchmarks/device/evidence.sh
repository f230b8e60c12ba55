#!/usr/bin/env bash
# One device call (about 7 min; run from the repository root on the device): XLA command-buffer
# variants of a learning iteration, then forward RL (4 seeds) and the IRL grid (exact and tempered
# weights, 4 seeds each) side by side with the fastest flags, each stopping at a time limit with
# a checkpoint; light run directories come back as $OUT/swarm_rl.tar and $OUT/swarm_irl.tar.
# Written for the device tool ($OUT); session 4 could not get a machine to run it.
export PYTHONUNBUFFERED=1
T0=$(date +%s)
nvidia-smi --query-gpu=name --format=csv,noheader | tee $OUT/gpu.txt
(python -m imarl_jax.demos swarm --num 50 --min-rotation 0.8 --seed 0 --out data/swarm_milling.npz --no-progress > $OUT/demos.log 2>&1) &
V1="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"
V2="$V1 --xla_gpu_command_buffer_unroll_loops=true"
for flags in "$V1" ""; do
  XLA_FLAGS="$flags" XLA_PYTHON_CLIENT_MEM_FRACTION=0.2 timeout 60 python benchmarks/iteration_cost.py --phases learn --seeds 4 --iterations 1000 2>&1 | tail -1 | tee -a $OUT/variants.jsonl
done
BEST=$(python - <<'PY'
import json, os
best = ("", 1e9)
for line in open(os.environ["OUT"] + "/variants.jsonl"):
    try: d = json.loads(line)
    except Exception: continue
    if d["ms_per_iteration"] < best[1]: best = (d["xla_flags"], d["ms_per_iteration"])
print(best[0])
PY
)
echo "best flags: '$BEST' after $(( $(date +%s) - T0 )) s"; wait
LEFT=$(( 340 - ($(date +%s) - T0) - 60 ))
O="--no-progress --set train.checkpoint_every=100000000 --set train.keep_checkpoints=1 --time-limit $LEFT"
(XLA_FLAGS="$BEST" XLA_PYTHON_CLIENT_MEM_FRACTION=0.3 timeout $(( LEFT + 100 )) python -m imarl_jax.train --config configs/swarm_rl.yaml --seeds 4 $O --out runs/swarm_rl > $OUT/rl.log 2>&1) &
XLA_FLAGS="$BEST" XLA_PYTHON_CLIENT_MEM_FRACTION=0.55 timeout $(( LEFT + 100 )) python -m imarl_jax.train --config configs/swarm_irl.yaml --seeds 4 --sweep gcl.weight_temperature=1,1000 $O --out runs/swarm_irl > $OUT/irl.log 2>&1; wait
light() { tar cf $OUT/$2.tar -C $1 $(cd $1 && ls *.json *.jsonl *.yaml export.npz 2>/dev/null); }
light runs/swarm_rl swarm_rl; light runs/swarm_irl swarm_irl
tail -3 $OUT/rl.log $OUT/irl.log; echo "total $(( $(date +%s) - T0 )) s"
