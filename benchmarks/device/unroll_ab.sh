#!/usr/bin/env bash
# Issue 3's A/B of `train.scan_unroll` (iterations per trip of the block loop) on the swarm forward
# RL, 1 seed, with the default XLA flags and with command buffers (the loop kept on the device).
# One JSON line per case from benchmarks/train_throughput.py, each tagged with its unroll and flags;
# into $OUT/unroll_ab.jsonl when $OUT is set. Not timed yet; session 19's 1-seed case compiled in 16 s on an H200.
#
#   bash benchmarks/device/unroll_ab.sh [UNROLLS ...]     # default: 1 4 16
set -uo pipefail
out=${OUT:-/tmp}/unroll_ab.jsonl
unrolls=${*:-1 4 16}
for flags in "" "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"; do
  for u in $unrolls; do
    XLA_FLAGS=$flags timeout 120 python benchmarks/train_throughput.py --cases forward_rl --seeds 1 \
        --iterations 4000 --set train.scan_unroll=$u | tail -n 1 |
      python3 -c "import json, sys; r = json.loads(sys.stdin.read()); r.update(scan_unroll=$u, xla_flags='$flags'); print(json.dumps(r))" |
      tee -a "$out"
  done
done
