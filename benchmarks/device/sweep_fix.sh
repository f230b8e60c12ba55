#!/bin/bash
# Issue 5, session 58: the cost of one group of the paper's grid (24 points vmapped, the most an
# 80 GB card holds) with replay.insert's barrier (HEAD) and, with the time left, the tree before
# it (BASE, made as in irl24_fix.sh and carried). JSON lines in $OUT/sweep_fix.jsonl.
#   [POINTS=24] bash benchmarks/device/sweep_fix.sh [BASE]
# (session 59: POINTS=12; 24 ran out of memory on an H100 with either tree)
set -u
nvidia-smi --query-gpu=name --format=csv,noheader
export JAX_COMPILATION_CACHE_DIR=$PWD/.jax_cache XLA_PYTHON_CLIENT_MEM_FRACTION=0.9
T0=$(date +%s); B=${BUDGET:-540}
left() { echo $(( B - ($(date +%s) - T0) )); }
cost() {  # label, tree, extra arguments
  local t=$(( $(left) < 265 ? $(left) - 5 : 260 )); [ "$t" -gt 40 ] || return
  [ -e "$2/data" ] || ln -s "$PWD/data" "$2/data"
  (cd "$2" && timeout "$t" python benchmarks/sweep_cost.py --points ${POINTS:-24} "${@:3}") > /tmp/sweep.log 2>&1 \
      || { echo "$1: exit $? after $(( $(date +%s) - T0 )) s"; tail -n 3 /tmp/sweep.log; }
  grep '^{' /tmp/sweep.log | sed "s/^{/{\"code\": \"$1\", /" | tee -a "$OUT/sweep_fix.jsonl"; echo "t=$(( $(date +%s) - T0 ))"
}
mkdir -p data; cost head . --set train.max_vmapped=0  # POINTS, not the config's 12
[ -n "${1:-}" ] && cost base "$1"
