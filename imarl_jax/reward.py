"""Evaluate a learned reward from a run on any observations and actions.

    model = reward.load("runs/swarm_irl", seed=0)     # a gcl.LearnedReward
    r = model(obs, actions)                             # raw observations [..., D] -> rewards [...]
    R = model.returns(obs, actions)                     # episodes [K, T, N, ...] -> returns [K, N]

    python -m imarl_jax.reward --run runs/NAME [--seed i] [--step S] --demos FILE.npz [FILE.npz ...]
                               [--gamma G] [--ablate mean|zero] [--out rewards.npz]

The CLI reads any files in the demonstration format (`obs`, `actions`, optional `lengths`) and
prints one JSON line per file with the per-agent returns under the learned reward, so one call
ranks several behaviours (demonstrations, a policy's recorded episodes, other models) under one
reward, with the mean reward per valid step beside them (returns of episodes of different lengths
mix how long and how well; a reward with `gcl.absorbing` adds its absorbing state's reward,
which the returns count for every step after a termination); `--gamma` adds the discounted return from t = 0, which is what a
policy trained with that discount compares (a behaviour can win the undiscounted return and lose
the discounted one); `--out` (one file only) also saves the per-step rewards [K, T, N]. It works on
the light export, so a run trained on a GPU can be evaluated on a CPU.

`--ablate` asks what the reward pays for: each observation feature (and each action component
of a state-action reward) in turn is replaced by its mean over the file's valid steps (`mean`: how
much the reward uses the feature's variation within these episodes) or by zero (`zero`: what the
feature's level is worth, e.g. a forward velocity), and the line gets the return per agent of
every such copy and its change from the intact return.
"""

from __future__ import annotations

import argparse
import json
from typing import Sequence

import numpy as np

from imarl_jax import checkpoint, gcl
from imarl_jax.config import ConfigError, cli_main


def load(run_dir: str, seed: int = 0, step: int | None = None) -> gcl.LearnedReward:
    """The learned reward of seed index `seed` (0-based, into the run's seeds)."""
    return checkpoint.load_frozen_reward(run_dir, seed, step)


def ablation(model: gcl.LearnedReward, obs: np.ndarray, actions: np.ndarray, lengths: np.ndarray,
             mode: str) -> list[dict]:
    """Mean return per agent with one input feature replaced at a time (by its mean over the valid
    steps, or by zero), and its change from the intact return; observations first, then the
    actions of a state-action reward."""
    base = float(np.asarray(model.returns(obs, actions, lengths)).mean())
    valid = np.arange(obs.shape[1])[None, :, None] < np.asarray(lengths)[:, None, None]   # [K, T, 1]
    inputs = [("obs", obs)] + ([("action", actions)] if model.state_action else [])
    rows = []
    for name, x in inputs:
        for d in range(x.shape[-1]):
            value = x[..., d][np.broadcast_to(valid, x.shape[:-1])].mean() if mode == "mean" else 0.0
            copy = np.array(x, copy=True)
            copy[..., d] = value
            ablated = (copy, actions) if name == "obs" else (obs, copy)
            r = float(np.asarray(model.returns(*ablated, lengths)).mean())
            rows.append({"feature": f"{name}[{d}]", "value": float(value), "return": r, "change": r - base})
    return rows


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m imarl_jax.reward", description=__doc__.split("\n")[0])
    parser.add_argument("--run", required=True)
    parser.add_argument("--seed", type=int, default=None, help="seed index (default: every seed of the run)")
    parser.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest export)")
    parser.add_argument("--demos", required=True, nargs="+", help="episodes in the demonstration file format")
    parser.add_argument("--gamma", type=float, default=None,
                        help="also print the discounted return sum_t gamma^t r_t from t = 0")
    parser.add_argument("--ablate", choices=("mean", "zero"), default=None,
                        help="also score each input feature replaced, in turn, by its mean over the valid steps or by 0")
    parser.add_argument("--out", default=None, help="save per-step rewards [seeds, K, T, N] to this .npz")
    args = parser.parse_args(argv)
    if args.out and len(args.demos) > 1:
        raise ConfigError(f"--out: saves the rewards of one --demos file; got {len(args.demos)} files")
    if args.gamma is not None and not 0.0 < args.gamma <= 1.0:
        raise ConfigError(f"--gamma: a discount in (0, 1]; got {args.gamma}")
    from imarl_jax import demos as demos_lib
    episodes = [demos_lib.load(path) for path in args.demos]   # every file checked before any model loads
    seeds = checkpoint.load_export(args.run, args.step)["meta"]["seeds"]
    indices = range(len(seeds)) if args.seed is None else [args.seed]
    models = [load(args.run, i, args.step) for i in indices]
    for path, data in zip(args.demos, episodes):
        per_step = [np.asarray(model(data.obs, data.actions)) for model in models]
        per_agent = [np.asarray(model.returns(data.obs, data.actions, data.lengths)) for model in models]
        lengths = np.asarray(data.lengths)   # the loader fills in T for complete episodes
        valid = np.arange(data.obs.shape[1])[None, :, None] < lengths[:, None, None]   # [K, T, 1]
        # Per valid step: with `gcl.absorbing` the returns also hold the absorbing state's steps.
        extra = {"reward_per_step": [float(np.where(valid, r, 0.0).sum() / (lengths.sum() * r.shape[-1]))
                                     for r in per_step],
                 "mean_length": float(lengths.mean())}
        absorbing = [model.absorbing_reward(data.obs[0, 0, 0], data.actions[0, 0, 0]) for model in models]
        if absorbing[0] is not None:
            extra["absorbing_reward"] = [float(r) for r in absorbing]
        if args.gamma is not None:
            extra["gamma"] = args.gamma
            extra["discounted_return_per_agent"] = [
                float(np.asarray(model.discounted_returns(data.obs, data.actions, args.gamma, data.lengths)).mean())
                for model in models]
        if args.ablate is not None:
            extra["ablation_mode"] = args.ablate
            extra["ablation"] = [ablation(model, np.asarray(data.obs), np.asarray(data.actions), lengths, args.ablate)
                                 for model in models]
        if args.out:
            np.savez(args.out, rewards=np.stack(per_step), returns=np.stack(per_agent))
        print(json.dumps({"run": args.run, "demos": path, "episodes": int(data.obs.shape[0]),
                          "seeds": [seeds[i] for i in indices],
                          **({"step": args.step} if args.step is not None else {}),
                          "return_per_agent": [float(r.mean()) for r in per_agent],
                          "return_per_agent_std": [float(r.std()) for r in per_agent], **extra,
                          **({"out": args.out} if args.out else {})}))


main = cli_main(main)

if __name__ == "__main__":
    main()
