"""What fewer MJX solver iterations cost in parity with Gymnasium-v4, one JSON line per case.

    python benchmarks/mjx_parity.py [--tasks swimmer hopper walker2d] [--iterations 100 16 4 1]
                                    [--steps 120] [--seeds 3]

For each task and solver setting (`env.solver_iterations`, line search at half of it, at least
1), `imarl_jax.referee.parity` steps MJX and Gymnasium's CPU environment from the same states
with the same random actions over `--seeds` trajectories and reports the worst observation error
(relative to 1 + max |obs|), reward error and termination mismatches. Runs on the CPU; pair it
with `benchmarks/mjx_env.py --solver-iterations N` on a GPU for the speed side.
"""

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

import envs  # noqa: E402
from imarl_jax import referee  # noqa: E402


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["swimmer", "hopper", "walker2d"])
    parser.add_argument("--iterations", nargs="+", type=int, default=[100, 16, 4, 1])
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument("--seeds", type=int, default=3)
    args = parser.parse_args(argv)
    for task in args.tasks:
        for iterations in args.iterations:
            env = envs.make(task, solver_iterations=iterations, ls_iterations=max(1, iterations // 2))
            runs = [referee.parity(env, steps=args.steps, seed=s, action_scale=1.0) for s in range(args.seeds)]
            print(json.dumps({"benchmark": "mjx_parity", "task": task, "solver_iterations": iterations,
                              "ls_iterations": max(1, iterations // 2), "steps": args.steps, "seeds": args.seeds,
                              "obs_error": max(r["obs"] for r in runs), "reward_error": max(r["reward"] for r in runs),
                              "termination_mismatches": sum(r["termination_mismatches"] for r in runs),
                              "backend": jax.default_backend()}), flush=True)


if __name__ == "__main__":
    main()
