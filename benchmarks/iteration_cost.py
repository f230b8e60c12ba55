"""Milliseconds per training iteration while replay fills and while learning, one JSON line each.

    python benchmarks/iteration_cost.py [--config configs/swarm_rl.yaml] [--seeds 2]
                                        [--iterations 1000] [--phases fill learn]
                                        [--set replay.capacity=32768 ...]

The figure that exposes O(capacity) work per iteration: run it at two capacities; an iteration
whose cost grows with `replay.capacity` copies replay (docs/RESULTS.md, session 3). The learning
phase starts from `replay.start_size` = 1000 so that filling takes little time; `--iterations`
is rounded to whole blocks.
"""

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from imarl_jax import config as cfg  # noqa: E402
from imarl_jax import runner, train  # noqa: E402


def timed(advance, state, hp, step, demos):
    start = time.perf_counter()
    state, _ = advance(state, hp, jnp.int32(step), demos)
    jax.block_until_ready(state)
    return state, time.perf_counter() - start


def prepare(config_path: str, overrides: list[str], seeds: int, iterations: int, phase: str):
    """A trainer and seed-batched states ready for `iterations` (rounded to blocks) timed
    iterations of `phase`: "fill" from iteration 0, "learn" from a replay already past a
    start size of 1000. Returns (config, trainer, hp, demos, state, first iteration, n, advance)."""
    extra = ["replay.start_size=1000"] if phase == "learn" else []
    config = cfg.load_config(config_path, extra + overrides)
    runner.ensure_demos(config)
    trainer = train.make_train(config)
    hp, demos = trainer.hparams(), trainer.demo_data()
    b = trainer.block_length
    n = max(b, iterations // b * b)
    state = train.init_states(trainer, list(range(seeds)))
    first = trainer.learning_starts() if phase == "learn" else 0
    if phase == "fill" and n * 2 > trainer.learning_starts():
        raise SystemExit(f"--iterations {n}: learning would start before the timed call ends "
                         f"(at iteration {trainer.learning_starts()})")
    if first:
        state, _ = train.make_advance(trainer, first)(state, hp, jnp.int32(0), demos)
    return config, trainer, hp, demos, state, first, n, train.make_advance(trainer, n)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/swarm_rl.yaml")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--iterations", type=int, default=1000)
    parser.add_argument("--phases", nargs="+", choices=("fill", "learn"), default=["fill", "learn"])
    parser.add_argument("--set", action="append", default=[])
    args = parser.parse_args(argv)
    for phase in args.phases:
        config, trainer, hp, demos, state, first, n, advance = prepare(args.config, args.set, args.seeds,
                                                                        args.iterations, phase)
        state, compile_s = timed(advance, state, hp, first, demos)
        state, wall = timed(advance, state, hp, first + n, demos)
        print(json.dumps({"benchmark": "iteration_cost", "config": args.config, "phase": phase,
                          "seeds": args.seeds, "capacity": config.replay.capacity, "iterations": n,
                          "ms_per_iteration": 1e3 * wall / n, "compile_and_first_call_s": compile_s,
                          "backend": jax.default_backend(),
                          "device": getattr(jax.devices()[0], "device_kind", "cpu"), "jax": jax.__version__,
                          "xla_flags": os.environ.get("XLA_FLAGS", "")}),
              flush=True)


main = cfg.cli_main(main)  # a bad --set: one line, exit code 2

if __name__ == "__main__":
    main()
