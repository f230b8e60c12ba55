"""Environment steps per second of the MJX tasks, one JSON line per (task, E).

    python benchmarks/mjx_env.py [--tasks swimmer hopper walker2d] [--sizes 1 64 1024 4096]
                                 [--steps 100] [--solver-iterations 16] [--mjx-step] [--brax]

Each case jits `steps` vmapped steps of E environments as one scan (random actions in the box,
no resets: the physics cost is what is measured) and reports environment steps per second and the
compile time. `--brax` adds Brax's own MJX Hopper and Walker2d (`brax.envs`, backend mjx), run
the same way, as a peer (Brax's models are tuned for speed, so they are not the same physics).
`--mjx-step` steps with `mujoco.mjx.step` instead of the default RK4 stage loop
(`env.rk4_stage_loop=false`), for the A/B of compile time and speed.
"""

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

import envs  # noqa: E402


def time_steps(reset, step, act_dim: int, low: float, high: float, size: int, steps: int) -> tuple[float, float]:
    """(compile seconds, environment steps per second) of `steps` steps of `size` environments."""
    @jax.jit
    def run(key):
        k_reset, k_act = jax.random.split(key)
        state = jax.vmap(reset)(jax.random.split(k_reset, size))

        def one(state, k):
            action = jax.random.uniform(k, (size, act_dim), minval=low, maxval=high)
            return jax.vmap(step)(state, action), None

        state, _ = jax.lax.scan(one, state, jax.random.split(k_act, steps))
        return state

    start = time.perf_counter()
    jax.block_until_ready(run(jax.random.PRNGKey(0)))
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    jax.block_until_ready(run(jax.random.PRNGKey(1)))
    return compile_s, size * steps / (time.perf_counter() - start)


def ours(task: str, iterations: int, stage_loop: bool = True):
    env = envs.make(task, solver_iterations=iterations, ls_iterations=max(1, iterations // 2),
                    rk4_stage_loop=stage_loop)
    reset = lambda k: env.reset(k)[0]  # noqa: E731
    step = lambda s, a: env.step(s, a[None])[0]  # noqa: E731
    return reset, step, env.act_dim, env.action_low, env.action_high


def brax_peer(task: str):
    from brax import envs as brax_envs
    env = brax_envs.get_environment(task, backend="mjx")
    return env.reset, env.step, env.action_size, -1.0, 1.0


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="*", default=["swimmer", "hopper", "walker2d"])
    parser.add_argument("--sizes", nargs="+", type=int, default=[1, 64, 1024, 4096])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--solver-iterations", type=int, default=16, help="line search: half of it")
    parser.add_argument("--mjx-step", action="store_true", help="mujoco.mjx.step, not the RK4 stage loop")
    parser.add_argument("--brax", action="store_true", help="also Brax's MJX hopper and walker2d")
    args = parser.parse_args(argv)
    cases = [("imarl_jax", t) for t in args.tasks]
    if args.brax:
        cases += [("brax", t) for t in ("hopper", "walker2d")]
    for source, task in cases:
        reset, step, act_dim, low, high = ours(task, args.solver_iterations, not args.mjx_step) if source == "imarl_jax" else brax_peer(task)
        for size in args.sizes:
            compile_s, rate = time_steps(reset, step, act_dim, low, high, size, args.steps)
            print(json.dumps({"benchmark": "mjx_env", "source": source, "task": task, "num_envs": size,
                              "steps": args.steps, "solver_iterations": args.solver_iterations if source == "imarl_jax" else None,
                              "rk4_stage_loop": (not args.mjx_step) if source == "imarl_jax" else None,
                              "env_steps_per_s": rate, "compile_s": compile_s, "backend": jax.default_backend(),
                              "device": getattr(jax.devices()[0], "device_kind", "cpu"), "jax": jax.__version__}),
                  flush=True)


if __name__ == "__main__":
    main()
