#!/bin/bash
# Issue 3's A/B of the policy update on one card: an older checkout (BASE) against this one:
# forward-RL throughput at 1 and 32 environments per iteration, then benchmarks/update_cost.py on
# both (the new one with Adam over one flat vector too), the new one with JAX_DEFAULT_PRNG_IMPL=unsafe_rbg,
# then a kernel profile of this checkout at 32 environments. Each step runs only while
# BUDGET seconds (default 400) leave room for it; JSON lines go to $OUT.
#
#   mkdir -p runs/base && git archive ee7f519 imarl_jax envs benchmarks configs pyproject.toml | tar -x -C runs/base
#   git show 2bcd57a:benchmarks/update_cost.py > runs/base/benchmarks/update_cost.py  # (ee7f519 predates it; later ones need vracer.gradient_step)
#   BUDGET=400 bash benchmarks/device/update_ab.sh runs/base     # carry runs/base (under 1 MB)
set -u
BASE=${1:-runs/base}
nvidia-smi --query-gpu=name --format=csv,noheader
T0=$(date +%s); B=${BUDGET:-400}
left() { echo $(( B - ($(date +%s) - T0) )); }
tp() { (cd "$1" && timeout "$5" python benchmarks/train_throughput.py --cases forward_rl --seeds 1 --iterations "$3" \
          --set train.num_envs="$2" 2>&1 | grep '^{' | sed "s/^{/{\"code\": \"$4\", \"num_envs\": $2, /"); }
for e in 1 32; do
  it=2000; [ $e = 32 ] && it=500
  for v in old new; do
    d=.; [ $v = old ] && d=$BASE
    [ "$(left)" -gt 70 ] && tp "$d" $e $it $v 90 | tee -a "$OUT/throughput.jsonl"
    echo "t=$(( $(date +%s) - T0 ))"
  done
done
V="update unroll8 no_write_back fixed_batch"
[ "$(left)" -gt 80 ] && timeout 100 python benchmarks/update_cost.py --updates 4000 --variants $V flat_update flat_fixed_batch 2>&1 | grep '^{' \
    | sed 's/^{/{"code": "new", /' | tee -a "$OUT/update_cost.jsonl"
# The update's random draws as one RngBitGenerator op instead of threefry's kernels (other streams).
[ "$(left)" -gt 70 ] && JAX_DEFAULT_PRNG_IMPL=unsafe_rbg tp . 1 2000 new_rbg 90 | tee -a "$OUT/throughput.jsonl"
[ "$(left)" -gt 80 ] && (cd "$BASE" && timeout 80 python benchmarks/update_cost.py --updates 4000 --variants $V 2>&1 | grep '^{' \
    | sed 's/^{/{"code": "old", /') | tee -a "$OUT/update_cost.jsonl"
[ "$(left)" -gt 70 ] && timeout $(( $(left) - 5 )) python benchmarks/profile_iteration.py --iterations 100 --top 300 \
    --set train.num_envs=32 2>&1 | grep '^{' > "$OUT/profile32_new.json"
echo "t=$(( $(date +%s) - T0 ))"
