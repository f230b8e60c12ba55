#!/usr/bin/env bash
# Referee every checkpoint of a MuJoCo run in Gymnasium, on CPU cores: on the device beside the
# training run, or on any machine from a light copy (each checkpoint's light export, exports/N.npz):
#
#   bash benchmarks/device/referee.sh RUN_DIR GYM_ID [JOBS]     # e.g. runs/w2d_bc4 Walker2d-v4 12
#
# One `evaluate --step N --all-seeds --gymnasium GYM_ID` per checkpoint (policy mean, 10 episodes),
# JOBS at a time (default 12), each on the CPU (JAX_PLATFORMS=cpu: the GPU stays the training run's).
# The JSON lines go to RUN_DIR/evaluation.jsonl, which `analyze` draws on the validation figure;
# steps already there are skipped, so a second call only adds the new checkpoints. Carry .whl.
run=$1; gym=$2; jobs=${3:-12}
out="$run/evaluation.jsonl"; touch "$out"
done_steps=$(python3 -c "import json,sys; print(' '.join(sorted({str(json.loads(l)['env_steps']) for l in open(sys.argv[1]) if l.strip()})))" "$out")
todo=()
for step in $( (ls "$run/checkpoints" 2>/dev/null; ls "$run/exports" 2>/dev/null | sed 's/\.npz$//') \
             | grep -E '^[0-9]+$' | sort -nu); do   # not orbax's *.orbax-checkpoint-tmp-* directories
  [[ " $done_steps " == *" $step "* ]] && continue
  todo+=("$step")
done
echo "refereeing ${#todo[@]} checkpoints of $run in $gym: ${todo[*]}"
[ ${#todo[@]} -eq 0 ] && exit 0
tmp=$(mktemp -d)
printf '%s\n' "${todo[@]}" | JAX_PLATFORMS=cpu xargs -P "$jobs" -I{} sh -c \
  "python3 -m imarl_jax.evaluate --run '$run' --step {} --all-seeds --gymnasium '$gym' > '$tmp/{}.jsonl' 2> '$tmp/{}.err' || tail -n 3 '$tmp/{}.err'"
for step in $(printf '%s\n' "${todo[@]}" | sort -n); do grep "^{" "$tmp/$step.jsonl" >> "$out"; done
python3 - "$out" <<'EOF'
import json, sys
for line in open(sys.argv[1]):
    r = json.loads(line)
    up = sum(length >= 1000 for length in r["lengths"])
    print(f"step {r['env_steps']} seed {r['seed']}: {r['return_mean']:.0f} +- {r['return_std']:.0f} ({up}/{len(r['lengths'])} full)")
EOF
