#!/usr/bin/env bash
# Issue 4: does the 24-neighbour IRL policy reach rotation 0.8 once its reward stops moving? Each
# seed's policy and reward from the light export of an IRL run (default: session 19's, 2.05 M
# steps, evaluation 0.64-0.73) go on as forward RL against that reward, frozen
# (`reward.init_policy`), one process per seed side by side on the card. Run from the repository
# root on the device; returns when all end (TIME_LIMIT seconds of training, default 300), after
# 10 policy-mean episodes each. Light directories come back as $OUT/c24_I.tar. START_SIZE sets
# replay.start_size (the config's 131,072 steps before the first update; a started policy needs
# fewer).
#
#   bash benchmarks/device/continue24.sh [IRL_RUN] [SEED_INDEX ...]     # default seeds: 0 1 2 3
set -uo pipefail
src=${1:-docs/runs/swarm_irl24_negatives_h200}; shift || true
seeds=${*:-0 1 2 3}
mkdir -p runs  # ignored by git: absent on a fresh device
export XLA_FLAGS=${XLA_FLAGS:---xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL}
for i in $seeds; do
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.2 bash benchmarks/device/detached.sh start runs/c24_$i --config "$src/config.yaml" \
    --set gcl.enabled=false --set reward.from="$src" --set reward.seed=$i --set reward.init_policy=true \
    --set train.total_steps=2000000 --set train.checkpoint_every=50000000 --set train.keep_checkpoints=1 \
    ${START_SIZE:+--set replay.start_size=$START_SIZE} --time-limit "${TIME_LIMIT:-300}" | tail -n 1
done
for i in $seeds; do bash benchmarks/device/detached.sh watch runs/c24_$i 900 | tail -n 3; done
for i in $seeds; do
  python -m imarl_jax.evaluate --run runs/c24_$i --episodes 10 > runs/c24_$i/evaluation.jsonl &&
    python3 -c "import json, sys; r = json.load(open(sys.argv[1])); print('c24_$i', r['env_steps'], round(r['rotation_mean'], 3), round(r['polarization_mean'], 2), round(r['school_radius_mean'], 2), round(r['learned_return_mean'], 2))" runs/c24_$i/evaluation.jsonl
  [ -n "${OUT:-}" ] && tar cf "$OUT/c24_$i.tar" --exclude=checkpoints -C runs/c24_$i .
done
