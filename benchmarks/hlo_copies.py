"""Large copies in the compiled training program, and in which loop they run: one JSON line.

    python benchmarks/hlo_copies.py [--config configs/swarm_rl.yaml] [--seeds 1]
                                    [--iterations 2000] [--min-mb 1] [--set k=v ...]

Compiles (does not run) one learning `advance` of `--iterations` iterations for the default
backend, configured as benchmarks/iteration_cost.py's learning phase, and reads XLA's optimised
HLO: every `copy` / `copy-start` of at least `--min-mb` MB, how often it runs per call (the
product of the known trip counts of the loops around it; a branch counts as taken, so an upper
bound; a loop whose trip count XLA does not know counts the chunk's number of blocks) and the MB
it moves per call. `copy_mb_per_iteration`: what the copies that run at least once per iteration
move, per iteration; `launches_per_iteration`: device operations (on a GPU,
kernels) per iteration, a branch counted as its larger side, block-end work amortised;
`launches_per_iteration_rng_unrolled` counts each of the rolled threefry loops that JAX emits on
the CPU only as one operation (on the CPU they are three quarters of the count; a GPU program
has the hash unrolled into fusions instead). A
replay-sized copy inside the per-iteration scan costs a memory sweep per iteration; this finds it
without a profiler (session 5: the IRL iteration on an H200 was 4x slower in a multi-block call
than in a one-block call).
"""

import argparse
import collections
import json
import os
import re
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from imarl_jax import config as cfg  # noqa: E402
from imarl_jax import runner, train  # noqa: E402

BYTES = {"f64": 8, "s64": 8, "u64": 8, "f32": 4, "s32": 4, "u32": 4, "bf16": 2, "f16": 2, "s16": 2,
         "u16": 2, "s8": 1, "u8": 1, "pred": 1}
COMPUTATION = re.compile(r"^(?:ENTRY )?%?([\w.\-]+) .*\{\s*$")
INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = (.*?) ([\w\-]+)\((.*)$")
ARRAY = re.compile(r"\b(f64|s64|u64|f32|s32|u32|bf16|f16|s16|u16|s8|u8|pred)\[([\d,]*)\]")
TRIPS = re.compile(r'"known_trip_count":\{"n":"(\d+)"\}')
CALLEE = re.compile(r"\b(body|condition|to_apply|calls|true_computation|false_computation|branch_computations)="
                    r"(\{[^}]*\}|%?[\w.\-]+)")


def nbytes(shape_text: str) -> int:
    total = 0
    for dtype, dims in ARRAY.findall(shape_text):
        n = 1
        for d in filter(None, dims.split(",")):
            n *= int(d)
        total += n * BYTES[dtype]
    return total


def parse(hlo: str, unknown_trips: int = 1):
    """(instructions per computation, callees per computation as (kind, callee, trip count, op,
    calling instruction)); a loop without a known trip count counts `unknown_trips` trips."""
    instructions, callees, current = collections.defaultdict(list), collections.defaultdict(list), None
    for line in hlo.splitlines():
        m = COMPUTATION.match(line)
        if m:  # headers start in column 0, instructions are indented
            current = m.group(1)
            continue
        m = INSTRUCTION.match(line)
        if not m or current is None:
            continue
        name, shape, op, rest = m.groups()
        instructions[current].append((name, shape, op))
        trips = TRIPS.search(rest)
        for kind, target in CALLEE.findall(rest):
            n = (int(trips.group(1)) if trips else unknown_trips) if kind in ("body", "condition") else 1
            for t in target.strip("{}").split(","):
                callees[current].append((kind, t.strip().lstrip("%"), n, op, name))
    return instructions, callees


def entry_computation(hlo: str) -> str | None:
    return next((m.group(1) for line in hlo.splitlines() if line.startswith("ENTRY")
                 for m in [COMPUTATION.match(line)] if m), None)


def executions(callees, entry: str) -> dict[str, int]:
    """How often each computation reachable from `entry` runs per call, at most: the product of
    the known trip counts of the while loops around it (a branch counts as taken)."""
    runs, stack = {entry: 1}, [entry]
    while stack:
        c = stack.pop()
        for _, target, n, _, _ in callees.get(c, []):
            r = runs[c] * n
            if runs.get(target, 0) < r:
                runs[target] = r
                stack.append(target)
    return runs


def large_copies(hlo: str, min_bytes: int, unknown_trips: int = 1):
    """Copies of at least `min_bytes`, with how often they run per call and the MB moved per
    call (result size times runs), largest traffic first."""
    instructions, callees = parse(hlo, unknown_trips)
    entry = entry_computation(hlo)
    runs = executions(callees, entry) if entry else {}
    found = []
    for comp, rows in instructions.items():
        for name, shape, op in rows:
            size = nbytes(shape)
            if op in ("copy", "copy-start") and size >= min_bytes:
                n = runs.get(comp, 0)
                found.append({"computation": comp[:60], "runs_per_call": n, "instruction": name, "op": op,
                              "mb": round(size / 1e6, 2), "mb_per_call": round(n * size / 1e6, 1),
                              "shape": shape[:100]})
    return sorted(found, key=lambda r: -r["mb_per_call"])


NOT_LAUNCHED = {"parameter", "get-tuple-element", "tuple", "constant", "bitcast", "while", "conditional", "call",
                "after-all", "opt-barrier", "optimization-barrier", "partition-id", "replica-id"}


def rolled_rng_loops(hlo: str) -> set[str]:
    """The while instructions of JAX's threefry hash: JAX rolls the hash's five rounds into a
    `fori_loop` on the CPU only (`_threefry2x32_cpu_lowering_rule`); a GPU gets them unrolled
    into fusions. Recognised by the trip count and the u32[4] rotation constants they carry."""
    instructions, callees = parse(hlo)
    return {name for rows in callees.values() for kind, target, n, op, name in rows
            if op == "while" and kind == "body" and n == 5
            and any(shape.startswith("(") and "u32[4]" in shape for _, shape, _ in instructions.get(target, []))}


def launches_per_iteration(hlo: str, iterations: int, unknown_trips: int = 1, skip: set[str] = frozenset()) -> float:
    """Device operations (fusions, library calls, copies, ...) per call, divided by `iterations`:
    a while loop counts its body times its known trip count, a conditional its largest branch.
    On a GPU each is a kernel launch, so this is what launch latency multiplies; the block-end
    work is included, amortised over the iterations. The while instructions named in `skip` count
    as one operation each (`rolled_rng_loops`: on the CPU, what a GPU runs as a fusion)."""
    instructions, callees = parse(hlo, unknown_trips)
    entry = entry_computation(hlo)
    memo: dict[str, float] = {}

    def launches(comp: str) -> float:
        if comp not in memo:
            memo[comp] = 0.0  # guards against cycles
            own = sum(op not in NOT_LAUNCHED for _, _, op in instructions.get(comp, []))
            loops, branches = 0.0, collections.defaultdict(list)
            for kind, target, n, op, name in callees.get(comp, []):
                if op == "while" and name in skip:
                    loops += 1 if kind == "body" else 0
                elif op == "while":
                    loops += n * launches(target)
                elif op == "conditional":
                    branches[name].append(launches(target))
                elif op == "call":
                    loops += launches(target)
            memo[comp] = own + loops + sum(max(v) for v in branches.values())
        return memo[comp]

    return launches(entry) / iterations if entry else float("nan")


def memory_mb(compiled) -> dict:
    """XLA's buffer sizes of the compiled chunk, MB (state arguments, outputs aliased to them by the
    donation, temporaries): whether a seed count fits the card before it runs (an H100 holds 72 GB
    at the runs' memory fraction 0.9; near it XLA may rematerialise). Empty where the backend does
    not report them."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 -- not every backend implements it
        return {}
    names = ("argument_size_in_bytes", "output_size_in_bytes", "alias_size_in_bytes", "temp_size_in_bytes")
    return {f"{n.removesuffix('_size_in_bytes')}_mb": round(getattr(m, n) / 1e6, 1) for n in names
            if m is not None and hasattr(m, n)}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/swarm_rl.yaml")
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--iterations", type=int, default=2000)
    parser.add_argument("--min-mb", type=float, default=1.0)
    parser.add_argument("--top", type=int, default=30)
    parser.add_argument("--set", action="append", default=[])
    parser.add_argument("--dump", help="also write the optimised HLO text to this file")
    args = parser.parse_args(argv)
    config = cfg.load_config(args.config, ["replay.start_size=1000"] + args.set)  # as iteration_cost's learn phase
    runner.ensure_demos(config)
    trainer = train.make_train(config)
    hp, demos = trainer.hparams(), trainer.demo_data()
    b = trainer.block_length
    n = max(b, args.iterations // b * b)
    keys = jnp.stack([jax.random.PRNGKey(s) for s in range(args.seeds)])
    state = jax.eval_shape(lambda k: jax.vmap(trainer.init, in_axes=(0, None))(k, hp), keys)  # shapes only
    advance = train.make_advance(trainer, n)
    compiled = advance.lower(state, hp, jnp.int32(trainer.learning_starts()), demos).compile()
    hlo = compiled.as_text()
    if args.dump:
        with open(args.dump, "w") as f:
            f.write(hlo)
    # A loop whose trip count XLA does not know counts as the chunk's blocks (an upper bound for
    # any loop at block level; the block loop itself has a known count).
    copies = large_copies(hlo, int(args.min_mb * 1e6), unknown_trips=n // b)
    per_iteration = sum(c["mb_per_call"] for c in copies if c["runs_per_call"] >= n) / n  # in the iteration scan
    print(json.dumps({"benchmark": "hlo_copies", "config": args.config, "iterations": n, "seeds": args.seeds,
                      "copies": len(copies), "copy_mb_per_iteration": round(per_iteration, 2),
                      "launches_per_iteration": round(launches_per_iteration(hlo, n, unknown_trips=n // b), 1),
                      # The same with each rolled threefry loop (CPU only) counted as one operation.
                      "launches_per_iteration_rng_unrolled": round(launches_per_iteration(
                          hlo, n, unknown_trips=n // b, skip=rolled_rng_loops(hlo)), 1),
                      **memory_mb(compiled), "top": copies[:args.top], "backend": jax.default_backend(),
                      "device": getattr(jax.devices()[0], "device_kind", "cpu"), "jax": jax.__version__,
                      "xla_flags": os.environ.get("XLA_FLAGS", "")}), flush=True)


main = cfg.cli_main(main)

if __name__ == "__main__":
    main()
