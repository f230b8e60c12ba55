#!/usr/bin/env bash
# The 24-neighbour swarm IRL with zone-model schools as negatives and a reward step of 1e-3
# (RESULTS session 19: all 4 seeds at 0.64-0.73 by 2.05 M steps on an H200), detached, to the
# protocol's 5 M steps if the lease allows. Run from the repository root on the device:
#
#   bash benchmarks/device/irl24_negatives.sh [TIME_LIMIT_S] [train arguments ...]   # starts, returns
#   bash benchmarks/device/detached.sh watch runs/irl24neg 540                       # then, each call
#
# NEGATIVES=random takes 20 episodes of uniformly random turns instead (`demos random`: the
# dispersed fish of an untrained policy; RESULTS session 21) into runs/irl24rneg; NEGATIVES=merged
# both files' 40 episodes (`demos merge`) into runs/irl24mneg.
# The negatives file (about 260 MB, too large to carry) is generated here first (session 19: inside
# a 158 s call with three benchmarks on an H200).
set -euo pipefail
limit=${1:-1500}; shift || true
E="--set env.num_neighbours=24"
school=data/swarm_school_24_neighbours.npz; random=data/swarm_random_24_neighbours.npz
make_school() { [ -f "$school" ] || python -m imarl_jax.demos swarm --num 20 --min-rotation 0 --seed 7 \
    $E --set env.orientation_width=6 --out "$school" --no-progress; }
make_random() { [ -f "$random" ] || python -m imarl_jax.demos random --num 20 --seed 7 $E --out "$random"; }
case "${NEGATIVES:-school}" in
  school) make_school; negatives=$school; run=runs/irl24neg ;;
  random) make_random; negatives=$random; run=runs/irl24rneg ;;
  merged) make_school; make_random; negatives=data/swarm_school_random_24_neighbours.npz; run=runs/irl24mneg
          [ -f "$negatives" ] || python -m imarl_jax.demos merge "$school" "$random" --out "$negatives" ;;
  *) echo "NEGATIVES must be school, random or merged"; exit 2 ;;
esac
XLA_FLAGS=${XLA_FLAGS:---xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL} \
  bash benchmarks/device/detached.sh start $run --config configs/swarm_irl_24_neighbours.yaml --seeds 4 \
    --set gcl.negatives="$negatives" --set gcl.learning_rate=0.001 --set train.checkpoint_every=1000000 \
    --set train.keep_checkpoints=1 --time-limit "$limit" "$@"
