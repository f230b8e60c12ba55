#!/usr/bin/env bash
# Rank the learned rewards of a 24-neighbour swarm IRL run by how they score held-out behaviours,
# the screen that session 21 found rejects rewards that cannot guide a fresh policy (a reward that
# pays dispersed fish or a school at least as much as the demonstrations never transferred).
# Run from the repository root on the device, after benchmarks/device/irl24_negatives.sh:
#
#   bash benchmarks/device/score_rewards24.sh RUN_DIR      # prints JSON lines, then the pick
#
# Held-out episodes (seed 5, 10 each, not the negatives' seed 7) are made here first: random turns
# and zone-model schools (orientation width 6). Writes $OUT/scores.jsonl when $OUT is set.
set -euo pipefail
run=$1
E="--set env.num_neighbours=24"
random=data/swarm_random_24_neighbours_heldout.npz; school=data/swarm_school_24_neighbours_heldout.npz
[ -f "$random" ] || python -m imarl_jax.demos random --num 10 --seed 5 $E --out "$random"
[ -f "$school" ] || python -m imarl_jax.demos swarm --num 10 --min-rotation 0 --seed 5 $E \
    --set env.orientation_width=6 --out "$school" --no-progress
scores=${OUT:-/tmp}/scores.jsonl
python -m imarl_jax.reward --run "$run" --demos data/swarm_milling_24_neighbours.npz "$random" "$school" | tee "$scores"
python3 - "$scores" <<'PY'
import json, sys
rows = [json.loads(line) for line in open(sys.argv[1])]
demo, others = rows[0]["return_per_agent"], [r["return_per_agent"] for r in rows[1:]]
margins = [d - max(o[i] for o in others) for i, d in enumerate(demo)]
best = max(range(len(demo)), key=margins.__getitem__)
print(json.dumps({"margin_demos_over_best_heldout": margins, "pick_seed_index": best, "seeds": rows[0]["seeds"]}))
PY
