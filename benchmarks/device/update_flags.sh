#!/bin/bash
# Issue 3: one policy update's time (benchmarks/update_cost.py: `update` and `fixed_batch`, the
# latter with no replay access) under XLA / JAX settings that change how the small matmuls and
# their fusions compile. A small replay (filling the default one takes most of a call): `fixed_batch`
# does not depend on it, `update` a little (76.6 against 83.1 us at 262,144 on an H200, session 51). Each setting runs only while BUDGET seconds leave room.
#   BUDGET=240 bash benchmarks/device/update_flags.sh
#   ONLY="default autotune0" BUDGET=150 bash benchmarks/device/update_flags.sh   # a subset, in this order
set -u
nvidia-smi --query-gpu=name --format=csv,noheader
T0=$(date +%s); B=${BUDGET:-240}
left() { echo $(( B - ($(date +%s) - T0) )); }
one() {  # name, then env assignments
  local name=$1; shift
  [ -z "${ONLY:-}" ] || [[ " $ONLY " == *" $name "* ]] || return 0
  [ "$(left)" -gt 40 ] || return 0
  env "$@" timeout 60 python benchmarks/update_cost.py --updates 4000 --variants update fixed_batch \
      --set replay.capacity=32768 --set replay.start_size=8192 2>&1 | grep '^{' \
      | sed "s/^{/{\"setting\": \"$name\", /" | tee -a "$OUT/update_flags.jsonl"
  echo "t=$(( $(date +%s) - T0 ))"
}
one default XLA_FLAGS=
# (split-K off, --xla_gpu_enable_split_k_autotuning=false, is not a flag of jax 0.11.2's XLA: session 53)
one tf32_everywhere XLA_FLAGS= JAX_DEFAULT_MATMUL_PRECISION=tensorfloat32
one no_triton_gemm XLA_FLAGS=--xla_gpu_enable_triton_gemm=false
one command_buffers XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL
one no_command_buffers XLA_FLAGS=--xla_gpu_enable_command_buffer=
one autotune0 XLA_FLAGS=--xla_gpu_autotune_level=0
one bf16_bound XLA_FLAGS= JAX_DEFAULT_MATMUL_PRECISION=bfloat16
