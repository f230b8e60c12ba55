"""How good is the behaviour-cloning start (`gcl.bc_steps`) of an IRL config?

    python benchmarks/bc_start.py --config configs/walker2d_irl.yaml --set gcl.bc_steps=20000 [--seeds 2]

Builds the config's initial training states exactly as `python -m imarl_jax.train` would (one per
seed, vmapped), then reports for each seed the cloned policy's squared error on the demonstrations
(its mode against the demonstrated actions, valid steps only), and the environment return and
episode length of its policy-mean and sampled episodes. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from imarl_jax import distributions, evaluate, train
from imarl_jax.config import load_config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", default="configs/walker2d_irl.yaml")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--key", type=int, default=12345)
    args = parser.parse_args()

    config = load_config(args.config, args.set)
    trainer = train.make_train(config)
    t0 = time.time()
    states = jax.block_until_ready(train.init_states(trainer, train.seeds_of(config, args.seeds)))
    init_s = time.time() - t0
    demonstrations, _ = trainer.demo_data().split()
    mask = np.arange(demonstrations.obs.shape[1])[None, :] < np.asarray(demonstrations.length)[:, None]
    obs, action = np.asarray(demonstrations.obs)[mask], np.asarray(demonstrations.action)[mask]  # [M, N, .]
    p = trainer.policy
    result = {"benchmark": "bc_start", "config": args.config, "overrides": args.set,
              "bc_steps": config.gcl.bc_steps, "bc_fit_std": config.gcl.bc_fit_std, "init_s": round(init_s, 1),
              "demo_action_variance": float(np.mean(np.var(action.reshape(-1, action.shape[-1]), axis=0))),
              "seeds": []}
    for i in range(args.seeds):
        state = jax.tree_util.tree_map(lambda x: x[i], states)
        _, mean, std = jax.jit(trainer.network.apply)(state.policy_params, state.scaler.apply(jnp.asarray(obs)))
        mode = distributions.mode(p.kind, mean, p.low, p.high)
        row = {"seed": train.seeds_of(config, args.seeds)[i], "demo_mse": float(np.mean((np.asarray(mode) - action) ** 2)),
               "policy_std_mean": float(np.mean(std))}
        for sample in (False, True):
            traj = evaluate.rollout_policy(trainer, state.policy_params, state.scaler, jax.random.PRNGKey(args.key),
                                           args.episodes, sample=sample)
            s = evaluate.summarise(traj)
            tag = "sampled" if sample else "mean"
            row[f"{tag}_return_mean"], row[f"{tag}_returns"] = s["return_mean"], s["returns"]
            row[f"{tag}_lengths"] = s["lengths"]
        result["seeds"].append(row)
    result["wall_s"] = round(time.time() - t0, 1)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
