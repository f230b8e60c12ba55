"""Agent steps per second of the swarm's `step` (observation included), one JSON line per E.

    python benchmarks/swarm_env.py [--sizes 1 64 1024] [--steps 200]

Each measurement runs `steps` environment steps of E vmapped environments inside one jitted
`lax.scan` (random actions in the box, drawn inside the program), after a compile-and-warm-up
call, and reports the best of `--repeats` timed calls.
"""

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import envs  # noqa: E402


def measure(env, num_envs: int, steps: int, repeats: int) -> dict:
    keys = jax.random.split(jax.random.PRNGKey(0), num_envs)
    states, _ = jax.jit(jax.vmap(env.reset))(keys)

    @jax.jit
    def run(states, key):
        def body(carry, k):
            s, acc = carry
            a = jax.random.uniform(k, (num_envs, env.num_agents, env.act_dim),
                                   minval=env.action_low, maxval=env.action_high)
            s, obs, reward, *_ = jax.vmap(env.step)(s, a)
            return (s, acc + obs.sum() + reward.sum()), None
        (states, acc), _ = jax.lax.scan(body, (states, jnp.float32(0)), jax.random.split(key, steps))
        return states, acc

    start = time.perf_counter()
    jax.block_until_ready(run(states, jax.random.PRNGKey(1)))
    compile_s = time.perf_counter() - start
    best = float("inf")
    for r in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(run(states, jax.random.PRNGKey(2 + r)))
        best = min(best, time.perf_counter() - start)
    device = jax.devices()[0]
    return {"benchmark": "swarm_env", "E": num_envs, "N": env.num_agents, "steps": steps,
            "agent_steps_per_s": num_envs * env.num_agents * steps / best,
            "env_steps_per_s": num_envs * steps / best, "compile_and_first_call_s": round(compile_s, 3),
            "backend": jax.default_backend(), "device": getattr(device, "device_kind", str(device)),
            "jax": jax.__version__}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    env = envs.make("swarm")
    for e in args.sizes:
        print(json.dumps(measure(env, e, args.steps, args.repeats)), flush=True)


if __name__ == "__main__":
    main()
