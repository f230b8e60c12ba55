"""Training throughput of the swarm (and MJX Hopper) configurations, one JSON line per case.

    python benchmarks/train_throughput.py [--cases forward_rl irl hopper_rl hopper_irl] [--seeds 1 8]
                                          [--iterations 2000] [--config FILE] [--set KEY=VALUE ...]

Cases: `forward_rl` (configs/swarm_rl.yaml) and `irl` (configs/swarm_irl.yaml, whose demonstration
file is generated first if missing); `hopper_rl` and `hopper_irl` (configs/hopper_*.yaml; the IRL
case needs data/hopper_expert.npz, recorded from an expert run with `demos from-run`). Replay is
filled past `start_size` (set small here, so updates start at once) before timing; each case
reports policy updates and environment steps per second of `advance`, compile time and the bytes
of training state per seed (the replay memory dominates). The IRL cases add the time of one
reward update (background insert with its cache row and columns, the Adam step, the replay reward
refresh and V-tbc recomputation) and the share of the wall time that reward updates take at the
configured `gcl.reward_every`; compare their `wall_s` with the forward case's at the same
iterations for the IRL/RL ratio.
"""

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

from imarl_jax import config as cfg  # noqa: E402
from imarl_jax import runner, train  # noqa: E402


def state_bytes(state) -> int:
    return sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(state))


CONFIGS = {"forward_rl": "configs/swarm_rl.yaml", "irl": "configs/swarm_irl.yaml",
           "hopper_rl": "configs/hopper_rl.yaml", "hopper_irl": "configs/hopper_irl.yaml"}


def time_reward_update(trainer, state, hp, demos, repeats: int = 5) -> float:
    """Seconds per reward update of seed-batched states, measured on its own."""
    step = jax.numpy.int32(trainer.learning_starts())
    update = jax.jit(jax.vmap(lambda s, k: trainer._reward_update(s, hp, k, step, demos)))
    keys = jax.random.split(jax.random.PRNGKey(0), state.env_steps.shape[0])
    jax.block_until_ready(update(state, keys))
    start = time.perf_counter()
    for _ in range(repeats):
        out = update(state, keys)
    jax.block_until_ready(out)
    return (time.perf_counter() - start) / repeats


def measure(config, seeds: int, iterations: int, case: str) -> dict:
    trainer = train.make_train(config)
    hp = trainer.hparams()
    demos = trainer.demo_data()
    state = train.init_states(trainer, list(range(seeds)))
    per_seed = state_bytes(state) // seeds
    warm = trainer.learning_starts()  # fill replay to start_size and fit the scaler
    state, _ = train.make_advance(trainer, warm)(state, hp, jax.numpy.int32(0), demos)
    advance = train.make_advance(trainer, iterations)
    start = time.perf_counter()
    state, m = advance(state, hp, jax.numpy.int32(warm), demos)
    jax.block_until_ready(state)
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    state, m = advance(state, hp, jax.numpy.int32(warm + iterations), demos)
    jax.block_until_ready(state)
    wall = time.perf_counter() - start
    updates = iterations * trainer.updates_per_iteration
    env_steps = iterations * config.train.num_envs
    extra = {}
    if trainer.learns_reward:
        reward_s = time_reward_update(trainer, state, hp, demos)
        per_step = reward_s / config.gcl.reward_every  # amortised over the reward interval
        extra = {"reward_every": config.gcl.reward_every, "reward_update_s": reward_s,
                 "reward_update_share": per_step * env_steps / wall,
                 "reward_updates_in_timed_call": int(iterations * config.train.num_envs // config.gcl.reward_every)}
    return {"benchmark": "train_throughput", "case": case, "seeds": seeds, **extra,
            "num_envs": config.train.num_envs, "num_agents": trainer.env.num_agents,
            "batch_time_steps": config.vracer.batch_size, "iterations": iterations,
            "policy_updates_per_s_per_seed": updates / wall, "env_steps_per_s_per_seed": env_steps / wall,
            "wall_s": wall, "compile_and_first_call_s": compile_s, "state_bytes_per_seed": per_seed,
            "backend": jax.default_backend(), "device": getattr(jax.devices()[0], "device_kind", "cpu"),
            "jax": jax.__version__}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--cases", nargs="+", default=["forward_rl"], choices=sorted(CONFIGS))
    parser.add_argument("--config", help="time this configuration file instead of the cases' (case name: its stem)")
    parser.add_argument("--set", action="append", default=[])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--iterations", type=int, default=2000)
    args = parser.parse_args(argv)
    cases = {os.path.splitext(os.path.basename(args.config))[0]: args.config} if args.config else \
        {case: CONFIGS[case] for case in args.cases}
    for case, path in cases.items():
        config = cfg.load_config(path, ["replay.start_size=2048", *args.set])
        runner.ensure_demos(config)
        for s in args.seeds:
            print(json.dumps(measure(config, s, args.iterations, case)), flush=True)


main = cfg.cli_main(main)  # a missing demonstration file or a bad --set: one line, exit code 2

if __name__ == "__main__":
    main()
