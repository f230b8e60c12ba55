#!/usr/bin/env bash
# A frozen 9-neighbour testbed reward (learned on 10 fish) trained into fresh policies at more
# fish, beside forward RL on the true rotation reward at the same size: issue 4's "reward transfer
# at 25 and at 50 fish" for a reward that transfers at 10 fish (RESULTS, session 22). Run from
# the repository root on the device:
#
#   bash benchmarks/device/transfer9.sh REWARD_RUN [FISH ...]        # default FISH: 25 50
#
# Each run: configs/quickstart.yaml's 200-step episodes and 4 environments, 9 neighbours in view,
# 4 policy seeds vmapped, 600k steps (TIME_LIMIT seconds at most, default 150), then 10
# policy-mean episodes per seed. H100 (session 22): 52-58 s of run wall time per run at 25 or
# 50 fish; the 320 s call held three runs and part of the fourth's evaluation (the slowest part).
# Light directories come back in $OUT/transfer9.tar.
set -uo pipefail
reward=$1; shift
fish=${*:-25 50}
export JAX_COMPILATION_CACHE_DIR=$PWD/.jax_cache
mkdir -p runs  # ignored by git: absent on a fresh device
C="--config configs/quickstart.yaml --set gcl.enabled=false --set env.num_neighbours=9 --set train.total_steps=600000
   --set train.log_every=20000 --set train.checkpoint_every=100000000 --set train.keep_checkpoints=1 --seeds 4
   --no-progress --time-limit ${TIME_LIMIT:-150}"
for f in $fish; do
  for kind in transfer rl; do
    run=runs/t9_${kind}_f$f
    extra=(); [ $kind = transfer ] && extra=(--set reward.from="$reward" --set reward.seed=0)
    python -m imarl_jax.train $C --set env.num_fish=$f "${extra[@]}" --out $run > $run.log 2>&1
    tail -n 2 $run.log
    python -m imarl_jax.evaluate --run $run --all-seeds --episodes 10 | tee $run/evaluation.jsonl |
      python3 -c "import json, sys; [print('$run', r['seed'], round(r['rotation_mean'], 3), round(r['polarization_mean'], 2), round(r['school_radius_mean'], 2)) for r in map(json.loads, sys.stdin)]"
    # After every run, so that a call cut short still brings back what finished.
    [ -n "${OUT:-}" ] && tar cf "$OUT/transfer9.tar" --exclude=checkpoints runs/t9_*
  done
done
