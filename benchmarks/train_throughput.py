"""Training throughput on the swarm configuration, one JSON line per case.

    python benchmarks/train_throughput.py [--config configs/swarm_rl.yaml] [--seeds 1 8] [--iterations 2000]

Replay is filled past `start_size` (set small here, so updates start at once) before timing; each
case reports policy updates and environment steps per second of `advance`, compile time and the
bytes of training state per seed (the replay memory dominates).
"""

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

from imarl_jax import config as cfg  # noqa: E402
from imarl_jax import train  # noqa: E402


def state_bytes(state) -> int:
    return sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(state))


def measure(config, seeds: int, iterations: int) -> dict:
    trainer = train.make_train(config)
    hp = trainer.hparams()
    state = train.init_states(trainer, list(range(seeds)))
    per_seed = state_bytes(state) // seeds
    warm = trainer.first_ready_iteration() + 1  # fill replay to start_size and fit the scaler
    state, _ = train.make_advance(trainer, warm)(state, hp, jax.numpy.int32(0))
    advance = train.make_advance(trainer, iterations)
    start = time.perf_counter()
    state, m = advance(state, hp, jax.numpy.int32(warm))
    jax.block_until_ready(state)
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    state, m = advance(state, hp, jax.numpy.int32(warm + iterations))
    jax.block_until_ready(state)
    wall = time.perf_counter() - start
    updates = iterations * trainer.updates_per_iteration
    env_steps = iterations * config.train.num_envs
    return {"benchmark": "train_throughput", "case": "forward_rl", "seeds": seeds,
            "num_envs": config.train.num_envs, "num_agents": trainer.env.num_agents,
            "batch_time_steps": config.vracer.batch_size, "iterations": iterations,
            "policy_updates_per_s_per_seed": updates / wall, "env_steps_per_s_per_seed": env_steps / wall,
            "wall_s": wall, "compile_and_first_call_s": compile_s, "state_bytes_per_seed": per_seed,
            "backend": jax.default_backend(), "device": getattr(jax.devices()[0], "device_kind", "cpu"),
            "jax": jax.__version__}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--config", default="configs/swarm_rl.yaml")
    parser.add_argument("--set", action="append", default=[])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--iterations", type=int, default=2000)
    args = parser.parse_args()
    config = cfg.load_config(args.config, ["replay.start_size=2048", *args.set])
    for s in args.seeds:
        print(json.dumps(measure(config, s, args.iterations)), flush=True)


if __name__ == "__main__":
    main()
