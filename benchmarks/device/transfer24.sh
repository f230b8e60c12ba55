#!/usr/bin/env bash
# Issue 4's reward transfer on the paper's task: a frozen 24-neighbour learned reward (from an IRL
# run directory, e.g. runs/irl24mneg of irl24_negatives.sh) trains fresh policies at 25 and at 50
# fish, both runs side by side on the card, detached (they outlive the call). Run from the
# repository root on the device:
#
#   bash benchmarks/device/transfer24.sh start REWARD_RUN SEED_INDEX [TIME_LIMIT_S]   # default 400
#   bash benchmarks/device/transfer24.sh watch SECONDS    # until both end, then 10 episodes each
#
# 4 policy seeds vmapped per run, 1 M steps at most; light directories come back as
# $OUT/t25.tar and $OUT/t50.tar (detached.sh), evaluations in them as evaluation.jsonl. At 25 fish
# `imarl_jax.selection` then lets every IRL seed's reward judge the IRL policies and the fresh
# ones (selection.jsonl in t25.tar: the pick for the transferred reward's group).
set -uo pipefail
mkdir -p runs  # ignored by git: absent on a fresh device
verb=$1; shift
export XLA_FLAGS=${XLA_FLAGS:---xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL}
case $verb in
  start)
    reward=$1; index=$2; limit=${3:-400}
    echo "$reward" > runs/transfer24.reward
    for f in 25 50; do  # replay per seed: about 3.1 GB at 25 fish, 6.2 GB at 50
      XLA_PYTHON_CLIENT_MEM_FRACTION=$([ $f = 25 ] && echo 0.35 || echo 0.55) bash benchmarks/device/detached.sh start runs/t$f \
        --config configs/swarm_transfer.yaml --seeds 4 --set reward.from="$reward" --set reward.seed="$index" \
        --set env.num_neighbours=24 --set env.num_fish=$f --set train.total_steps=1000000 \
        --set train.checkpoint_every=50000000 --set train.keep_checkpoints=1 --time-limit "$limit" || exit 1
    done ;;
  watch)
    end=$(( $(date +%s) + ${1:-300} ))
    for f in 25 50; do
      left=$(( end - $(date +%s) )); [ $left -lt 1 ] && left=1
      bash benchmarks/device/detached.sh watch runs/t$f $left | tail -n 6
    done
    for f in 25 50; do
      if [ -f runs/t$f/export.npz ] && ! kill -0 "$(cat runs/t$f.pid 2>/dev/null)" 2>/dev/null; then
        python -m imarl_jax.evaluate --run runs/t$f --all-seeds --episodes 10 > runs/t$f/evaluation.jsonl &&
          python3 -c "import json, sys; [print('t$f', r['seed'], round(r['rotation_mean'], 3), round(r['polarization_mean'], 2), round(r['school_radius_mean'], 2), round(r['learned_return_mean'], 2)) for r in map(json.loads, open(sys.argv[1]))]" runs/t$f/evaluation.jsonl
        reward=$(cat runs/transfer24.reward 2>/dev/null || true)
        if [ $f = 25 ] && [ -n "$reward" ] && [ -f "$reward/config.yaml" ]; then
          python -m imarl_jax.selection --rewards "$reward" --candidates "$reward" runs/t25 > runs/t25/selection.jsonl &&
            python3 -c "import json, sys; [print('jury', r.get('run', r.get('group')), r.get('seed', r.get('pick')), round(r['jury_score'], 2), round(r.get('rotation_mean', float('nan')), 3)) for r in map(json.loads, open(sys.argv[1]))]" runs/t25/selection.jsonl
        fi
        [ -n "${OUT:-}" ] && tar cf "$OUT/t$f.tar" --exclude=checkpoints -C runs/t$f .
      fi
    done ;;
  *) echo "usage: transfer24.sh start REWARD_RUN SEED_INDEX [TIME_LIMIT_S] | watch SECONDS"; exit 2 ;;
esac
