#!/bin/bash
# Issue 3, session 55: the minibatches of an iteration drawn at once and the loss summed for one
# update per iteration, against an older checkout (BASE, e.g. ecd207d) on one card, in one call
# (give it 560 s; on a fresh H200 in session 56 the first run of each code did not finish in
# 100 s, so each run now gets up to 180 s and a run that times out says so). Forward-RL throughput
# at 32 and 1 environments per iteration, old and new alternated twice (the second pair compiles
# from the cache), then update_cost.py's `update`, `update_no_loss` and `fixed_batch` here.
#
#   rm -rf runs/base && mkdir -p runs/base && git archive ecd207d imarl_jax envs benchmarks configs pyproject.toml | tar -x -C runs/base
#   bash benchmarks/device/sampling_ab.sh runs/base     # carry runs/base (under 1 MB); JSON lines in $OUT
# With a second checkout MID (session 56: 97c4f1f, before the episode ends were read once per
# iteration), E = 32 runs old, mid, new, new, mid, old: `sampling_ab.sh runs/base runs/mid`.
set -u
BASE=${1:-runs/base}; MID=${2:-}
nvidia-smi --query-gpu=name --format=csv,noheader
export JAX_COMPILATION_CACHE_DIR=$PWD/.jax_cache
T0=$(date +%s); B=${BUDGET:-540}
left() { echo $(( B - ($(date +%s) - T0) )); }
tp() { (cd "$1" && timeout "$5" python benchmarks/train_throughput.py --cases forward_rl --seeds 1 --iterations "$3" \
          --set train.num_envs="$2" > /tmp/tp.log 2>&1; rc=$?
      grep '^{' /tmp/tp.log | sed "s/^{/{\"code\": \"$4\", \"num_envs\": $2, /"
      [ $rc = 0 ] || echo "code $4, E = $2: exit $rc after $(( $(date +%s) - T0 )) s (124: its timeout of $5 s)" >&2); }
for e in 32 1; do
  it=500; [ $e = 1 ] && it=2000
  order="old new new old"; [ -n "$MID" ] && [ $e = 32 ] && order="old mid new new mid old"
  for v in $order; do
    d=.; [ $v = old ] && d=$BASE; [ $v = mid ] && d=$MID
    [ "$(left)" -gt 70 ] && tp "$d" $e $it $v $(( $(left) < 185 ? $(left) - 5 : 180 )) | tee -a "$OUT/sampling_ab.jsonl"
    echo "t=$(( $(date +%s) - T0 ))"
  done
done
[ "$(left)" -gt 80 ] && timeout $(( $(left) - 5 )) python benchmarks/update_cost.py --updates 4000 \
    --variants update update_no_loss fixed_batch --set replay.capacity=32768 --set replay.start_size=8192 2>&1 \
    | grep '^{' | sed 's/^{/{"code": "new", /' | tee -a "$OUT/sampling_ab.jsonl"
echo "t=$(( $(date +%s) - T0 ))"
# The optimised HLO of update_no_loss's loop (training's update but the last of each iteration), to
# count its kernels beside session 52's fixed_batch (33): $OUT/update_no_loss_hlo.tgz
if [ "$(left)" -gt 60 ]; then
  rm -rf /tmp/hlo; XLA_FLAGS="--xla_dump_to=/tmp/hlo --xla_dump_hlo_as_text" timeout $(( $(left) - 15 )) \
      python benchmarks/update_cost.py --updates 200 --variants update_no_loss \
      --set replay.capacity=32768 --set replay.start_size=8192 2>&1 | grep '^{'
  (cd /tmp/hlo && tar czf "$OUT/update_no_loss_hlo.tgz" $(ls | grep 'after_optimizations.txt$'))
fi
echo "t=$(( $(date +%s) - T0 ))"
