#!/usr/bin/env bash
# Issue 3's A/B of `train.scan_unroll` (iterations per trip of the block loop) on the swarm forward
# RL, 1 seed, with the default XLA flags and with command buffers (the loop kept on the device).
# One JSON line per case from benchmarks/train_throughput.py, each tagged with its unroll and flags
# (a case that gives no result within LIMIT seconds prints a line with "error"); into
# $OUT/unroll_ab.jsonl when $OUT is set. Session 38 (H200): unroll 1 compiled in 17-21 s and ran
# 6,100-6,140 updates/s; unroll 4 gave nothing within 120 s, hence LIMIT's default of 300.
#
#   LIMIT=300 bash benchmarks/device/unroll_ab.sh [UNROLLS ...]     # default: 1 4 16
set -uo pipefail
out=${OUT:-/tmp}/unroll_ab.jsonl
unrolls=${*:-1 4 16}
limit=${LIMIT:-300}
for flags in "" "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"; do
  for u in $unrolls; do
    start=$(date +%s)
    line=$(XLA_FLAGS=$flags timeout "$limit" python benchmarks/train_throughput.py --cases forward_rl --seeds 1 \
        --iterations 4000 --set train.scan_unroll=$u | tail -n 1)
    python3 -c "
import json, sys
line, u, flags, limit, took = sys.argv[1:]
try:
    r = json.loads(line)
except ValueError:
    r = {'benchmark': 'train_throughput', 'case': 'forward_rl', 'error': f'no result within {limit} s ({took} s)'}
r.update(scan_unroll=int(u), xla_flags=flags)
print(json.dumps(r))" "$line" "$u" "$flags" "$limit" "$(( $(date +%s) - start ))" | tee -a "$out"
    # a killed case's GPU memory takes seconds to come back: wait for it before the next one
    for _ in $(seq 30); do [ -z "$(nvidia-smi --query-compute-apps=pid --format=csv,noheader 2>/dev/null)" ] && break; sleep 1; done
  done
done
