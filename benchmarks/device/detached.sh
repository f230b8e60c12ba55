#!/usr/bin/env bash
# A training run that outlives device calls (run from the repository root on the device).
# The device ends a call's processes when the call returns, except those in their own process
# session, which run on while the machine stays warm (30 s idle). So `start` launches the run
# under setsid and returns at once; `watch` follows it; `stop` asks for the runner's clean stop
# (SIGTERM: the chunk in flight, a checkpoint, the light export) and waits for it. No restore or
# recompile between calls, unlike resume.sh. Every verb brings the light run directory back as
# $OUT/NAME.tar (config, metrics, summary, export.npz; no checkpoints), its exports/ as
# $OUT/NAME.exports_K.tar (parts under 15 MB; untar all beside NAME.tar) and the log as $OUT/NAME.log.
#
#   bash benchmarks/device/detached.sh start RUN_DIR [python -m imarl_jax.train arguments ...]
#   bash benchmarks/device/detached.sh watch RUN_DIR SECONDS   # returns early when the run ends
#   bash benchmarks/device/detached.sh stop RUN_DIR [SECONDS]   # SIGTERM, wait up to SECONDS (300)
#
# XLA_FLAGS and XLA_PYTHON_CLIENT_MEM_FRACTION (default 0.9) pass through to the run.
export PYTHONUNBUFFERED=1 JAX_COMPILATION_CACHE_DIR=$PWD/.jax_cache
verb=$1; run=$2; shift 2
name=$(basename "$run"); log="$run.log"; pidfile="$run.pid"
alive() { [ -f "$pidfile" ] && kill -0 "$(cat "$pidfile")" 2>/dev/null; }
report() {  # the newest metrics row per seed, one line each, and the light directory back
  [ -f "$run/metrics.jsonl" ] && python3 - "$run/metrics.jsonl" <<'EOF'
import json, sys
rows = {}
for line in open(sys.argv[1]):
    r = json.loads(line)
    rows[(r.get("point", 0), r["seed"])] = r
for (p, s), r in sorted(rows.items()):
    keys = ("env_steps", "rotation", "polarization", "school_radius", "mean_at_bound", "policy_std", "demo_return", "background_return", "ess", "wall_time")
    print(f"point {p} seed {s}: " + " ".join(f"{k}={r[k]:.4g}" for k in keys if isinstance(r.get(k), (int, float))))
EOF
  if [ -d "$run" ] && [ -n "$OUT" ]; then
    # A call brings back files of at most 16 MiB: the exports (about 1.2 MB per Hopper checkpoint of
    # 4 seeds) go in parts NAME.exports_K.tar of under 15 MB each beside NAME.tar (the rest).
    tar cf "$OUT/$name.tar" --exclude=checkpoints --exclude=exports -C "$run" . && cp "$log" "$OUT/$name.log" 2>/dev/null
    rm -f "$OUT/$name".exports_*.tar
    [ -d "$run/exports" ] && (cd "$run" && ls exports | sort -n | python3 -c "
import os, subprocess, sys
parts, size = [[]], 0
for f in sys.stdin.read().split():
    n = os.path.getsize('exports/' + f)
    if parts[-1] and size + n > 15_000_000: parts.append([]); size = 0
    parts[-1].append('exports/' + f); size += n
for k, files in enumerate(parts):
    subprocess.run(['tar', 'cf', sys.argv[1] + f'.exports_{k}.tar', *files], check=True)
" "$OUT/$name")
  fi
  return 0
}
case $verb in
  start)
    nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | tee "${OUT:-/tmp}/gpu.txt"
    if alive; then echo "$run is already running (pid $(cat "$pidfile"))"; exit 1; fi
    mkdir -p "$(dirname "$run")"
    XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.9} \
      setsid python -m imarl_jax.train "$@" --no-progress --out "$run" > "$log" 2>&1 < /dev/null &
    echo $! > "$pidfile"
    sleep 5
    if alive; then echo "started $run (pid $(cat "$pidfile")) at $(date -u +%H:%M:%S) UTC"
    else echo "$run ended at once:"; cat "$log"; exit 1; fi ;;
  watch)
    end=$(( $(date +%s) + ${1:-60} ))
    while alive && [ "$(date +%s)" -lt "$end" ]; do
      left=$(( end - $(date +%s) )); sleep $(( left > 60 ? 60 : (left > 0 ? left : 1) ))
      echo "--- $(date -u +%H:%M:%S) UTC"; report | tail -n 8
    done
    alive && echo "running" || { echo "ended:"; tail -n 5 "$log"; } ;;
  stop)
    if alive; then kill -TERM "$(cat "$pidfile")"; fi
    end=$(( $(date +%s) + ${1:-300} ))
    while alive && [ "$(date +%s)" -lt "$end" ]; do sleep 2; done
    alive && echo "still running after ${1:-300} s" || { echo "ended:"; tail -n 5 "$log"; } ;;
  *) echo "usage: detached.sh start|watch|stop RUN_DIR ..."; exit 2 ;;
esac
report
