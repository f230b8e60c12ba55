"""Print the XLA_FLAGS of the fastest variant in $OUT/variants.jsonl (iteration_cost lines), or ""
when no variant beats the default flags by at least 5% (a crashed variant has no line)."""
import json
import os

times = {}
for line in open(os.path.join(os.environ["OUT"], "variants.jsonl")):
    try:
        d = json.loads(line)
        times[d["xla_flags"]] = d["ms_per_iteration"]
    except (ValueError, KeyError):
        pass
base = times.get("", float("inf"))
faster = [f for f, t in times.items() if f and t < 0.95 * base]
print(min(faster, key=times.get) if faster else "")
