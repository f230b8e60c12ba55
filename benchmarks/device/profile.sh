#!/usr/bin/env bash
# Short device call (about 4 min): command-buffer variants of a learning iteration, then a
# kernel profile (benchmarks/profile_iteration.py). Run from the repository root on the device.
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv,noheader | tee $OUT/gpu.txt
V1="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"
for flags in "$V1" ""; do
  XLA_FLAGS="$flags" timeout 60 python benchmarks/iteration_cost.py --phases learn --seeds 1 --iterations 1000 2>&1 | tail -1 | tee -a $OUT/variants.jsonl
done
timeout 100 python benchmarks/profile_iteration.py --iterations 300 --top 60 > $OUT/profile.json 2> $OUT/profile.err
tail -c 300 $OUT/profile.err
python -c "
import json
for l in open('$OUT/variants.jsonl'):
    try: d=json.loads(l); print(d['seeds'], round(d['ms_per_iteration'],4), round(d['compile_and_first_call_s'],1), repr(d['xla_flags']))
    except Exception: print('bad', l[:200])
d=json.load(open('$OUT/profile.json')); print({k:v for k,v in d.items() if k!='top'})
[print(round(t['us_per_iteration'],1), t['per_iteration'], t['name']) for t in d['top'][:40]]
"
