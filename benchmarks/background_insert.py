"""Cost of putting M episodes into the GCL background set: one `gcl.insert` after another (as
the seeding and `gcl.background_inserts` did before session 33) against `gcl.insert_many`.

    python benchmarks/background_insert.py --config configs/walker2d_irl.yaml --inserts 16 [--sequential]

Shapes are the config's (demonstrations K x N trajectories, `gcl.background_size` slots of
`env.episode_length` steps, the policy network); the contents are random, the set full. Times the
compiled call (after one warm-up call), and prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp

from imarl_jax import gcl, train
from imarl_jax.config import load_config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", default="configs/walker2d_irl.yaml")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--inserts", type=int, default=16)
    parser.add_argument("--sequential", action="store_true", help="also time M single inserts in a row")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    config = load_config(args.config, args.set)
    trainer = train.make_train(config)
    env, demos = trainer.env, trainer.demo_data()
    slots, t, n = trainer.background_slots, env.episode_length, env.num_agents
    keys = jax.random.split(jax.random.PRNGKey(0), 6)
    params = trainer.network.init(keys[0], jnp.zeros((n, env.obs_dim)))
    snapshots = jax.vmap(lambda k: trainer.network.init(k, jnp.zeros((n, env.obs_dim))))(jax.random.split(keys[1], slots))
    bg = gcl.init_background(slots, t, n, env.obs_dim, env.act_dim, params).replace(
        obs=jax.random.normal(keys[2], (slots, t, n, env.obs_dim)), length=jnp.full((slots,), t, jnp.int32),
        snapshots=snapshots, filled=jnp.int32(slots))
    blank = gcl.Controller(weights=jnp.zeros((env.obs_dim + 1, env.act_dim)), std=jnp.ones((env.act_dim,)))
    state = gcl.GCLState(params=None, opt_state=None, controller=blank, background=bg,
                         log_q=jnp.zeros((1 + slots, demos.num_trajectories + slots * n)), num_updates=jnp.int32(0))
    m = args.inserts
    obs = jax.random.normal(keys[3], (m, t, n, env.obs_dim))
    action = jnp.clip(jax.random.normal(keys[4], (m, t, n, env.act_dim)), env.action_low, env.action_high)
    length = jnp.full((m,), t, jnp.int32)
    valid = jnp.ones((m,), bool)
    fns = (trainer._controller_fn(blank),)
    rescale = lambda x: x  # noqa: E731
    many = jax.jit(lambda s: gcl.insert_many(s, obs, action, length, params, jnp.int32(1), trainer._policy_log_prob,
                                             fns, demos, rescale, valid).log_q)

    def one_after_another(s):
        def body(i, s):
            return gcl.insert(s, obs[i], action[i], length[i], params, jnp.int32(1), trainer._policy_log_prob, fns,
                              demos, rescale)
        return jax.lax.fori_loop(0, m, body, s).log_q

    def timed(fn):
        jax.block_until_ready(fn(state))
        t0 = time.perf_counter()
        for _ in range(args.repeats):
            jax.block_until_ready(fn(state))
        return (time.perf_counter() - t0) / args.repeats

    result = {"benchmark": "background_insert", "config": args.config, "overrides": args.set, "inserts": m,
              "slots": slots, "trajectories": demos.num_trajectories + slots * n, "steps": t,
              "device": jax.devices()[0].device_kind, "insert_many_s": round(timed(many), 4)}
    if args.sequential:
        result["one_after_another_s"] = round(timed(jax.jit(one_after_another)), 4)
        result["speedup"] = round(result["one_after_another_s"] / result["insert_many_s"], 2)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
