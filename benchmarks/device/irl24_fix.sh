#!/bin/bash
# Issue 3/4, session 58: the IRL program copied replay's `visits` twice per iteration on the GPU
# (hlo_copies.py: 2 x 944 MB at 4 seeds of 24 neighbours; none on the CPU, none in forward RL).
# replay.insert now orders its read of the overwritten row before the in-place write with an
# optimization barrier. This checks on a card: training throughput of the 4-seed 24-neighbour IRL
# (folded network, the default), its per-iteration copies, and with the time left the same
# throughput of a baseline tree (BASE, e.g. `git archive` of the commit before, carried).
#   rm -rf runs/base && mkdir -p runs/base && git archive COMMIT imarl_jax envs benchmarks configs pyproject.toml | tar -x -C runs/base
#   bash benchmarks/device/irl24_fix.sh [BASE]      # JSON lines in $OUT/irl24_fix.jsonl
set -u
nvidia-smi --query-gpu=name --format=csv,noheader
export JAX_COMPILATION_CACHE_DIR=$PWD/.jax_cache
T0=$(date +%s); B=${BUDGET:-550}
left() { echo $(( B - ($(date +%s) - T0) )); }
CFG=configs/swarm_irl_24_neighbours.yaml
python -c "from imarl_jax import config as c, runner; runner.ensure_demos(c.load_config('$CFG', []))" 2>&1 | tail -n 1
speed() {  # label, tree
  local t=$(( $(left) < 305 ? $(left) - 5 : 300 )); [ "$t" -gt 40 ] || return
  [ -e "$2/data" ] || ln -s "$PWD/data" "$2/data"   # the demonstrations made above
  (cd "$2" && timeout "$t" python benchmarks/train_throughput.py --config $CFG --seeds ${SEEDS:-4} --iterations 2000) \
      > /tmp/speed.log 2>&1 || echo "$1: exit $? after $(( $(date +%s) - T0 )) s"
  grep '^{' /tmp/speed.log | sed "s/^{/{\"code\": \"$1\", /" | tee -a "$OUT/irl24_fix.jsonl"; echo "t=$(( $(date +%s) - T0 ))"
}
speed head .
t=$(( $(left) - 5 )); [ "$t" -gt 40 ] && timeout $(( t < 90 ? t : 90 )) python benchmarks/hlo_copies.py --config $CFG \
    --seeds ${SEEDS:-4} --top 4 2>&1 | grep '^{' | tee -a "$OUT/irl24_fix.jsonl"; echo "t=$(( $(date +%s) - T0 ))"
[ -n "${1:-}" ] && speed base "$1"
