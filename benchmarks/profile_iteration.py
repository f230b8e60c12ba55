"""Where a learning iteration's device time goes: GPU kernels per iteration from a profiler trace.

    python benchmarks/profile_iteration.py [--config configs/swarm_rl.yaml] [--seeds 1]
                                           [--iterations 1000] [--top 40] [--set k=v ...]

Fills replay past a small `start_size`, then traces one `advance` of `--iterations` learning
iterations with `jax.profiler` (CUPTI on a GPU) and prints one JSON line: wall ms per iteration,
device kernels per iteration, kernel ms per iteration, and the `--top` kernels by total time
(name, launches and microseconds per iteration). Kernel names are XLA's fusion names: run with
`XLA_FLAGS=--xla_dump_to=DIR --xla_dump_hlo_as_text` to read what each fusion computes. A kernel
count far above the arithmetic means launch latency, not work, sets the iteration time.
"""

import argparse
import collections
import glob
import gzip
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import iteration_cost  # noqa: E402
from imarl_jax import config as cfg  # noqa: E402


def device_events(trace_dir: str) -> tuple[list[dict], list[str]]:
    """Complete events of the device lanes (pid named /device:GPU:*) of a perfetto trace, and the
    names of all its lanes."""
    path = sorted(glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"), recursive=True)
                  + glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True))[-1]
    with gzip.open(path, "rt") as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    names = {e["pid"]: e["args"]["name"] for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    devices = {pid for pid, name in names.items() if "GPU" in name or "TPU" in name}
    return [e for e in events if e.get("ph") == "X" and e.get("pid") in devices], sorted(names.values())


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/swarm_rl.yaml")
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--iterations", type=int, default=500)
    parser.add_argument("--top", type=int, default=40)
    parser.add_argument("--set", action="append", default=[])
    args = parser.parse_args(argv)
    _, _, hp, demos, state, first, n, advance = iteration_cost.prepare(args.config, args.set, args.seeds,
                                                                       args.iterations, "learn")
    state, _ = advance(state, hp, jnp.int32(first), demos)  # compile
    jax.block_until_ready(state)
    trace_dir = tempfile.mkdtemp()
    options = jax.profiler.ProfileOptions()
    options.python_tracer_level = 0  # the trace keeps 1M events: leave them to the device
    options.host_tracer_level = 1
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True, profiler_options=options):
        start = time.perf_counter()
        state, _ = advance(state, hp, jnp.int32(first + n), demos)
        jax.block_until_ready(state)
        wall = time.perf_counter() - start
    events, lanes = device_events(trace_dir)
    total = collections.defaultdict(float)
    count = collections.Counter()
    for e in events:
        total[e["name"]] += float(e.get("dur", 0.0))
        count[e["name"]] += 1
    top = sorted(total, key=total.get, reverse=True)[:args.top]
    print(json.dumps({
        "benchmark": "profile_iteration", "config": args.config, "seeds": args.seeds, "iterations": n,
        "wall_ms_per_iteration": 1e3 * wall / n, "kernels_per_iteration": len(events) / n,
        "kernel_ms_per_iteration": 1e-3 * sum(total.values()) / n,
        "device": getattr(jax.devices()[0], "device_kind", "cpu"), "jax": jax.__version__, "lanes": lanes,
        "top": [{"name": k[:80], "per_iteration": count[k] / n, "us_per_iteration": total[k] / n} for k in top],
    }), flush=True)


main = cfg.cli_main(main)

if __name__ == "__main__":
    main()
