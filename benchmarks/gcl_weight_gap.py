"""How far a tempered importance weight lets a learned reward separate the demonstrations from the
background: one JSON line per weight temperature, from a run's full checkpoint.

    python benchmarks/gcl_weight_gap.py --run runs/NAME [--step S] [--seed i] [--temperatures 1 10 100 1000]

GCL's objective stops pushing the background's reward down once the demonstrations alone make up
the estimate of Z = sum_j w_j exp(R_j). With log w = -logsumexp_k(log alpha_k + log q_k / T),
that happens when R(demo) - R(background) exceeds roughly the gap between their log w, and that
gap shrinks as 1 / T. For every T this prints the median log w of the demonstrations and of the
background set, their gap, the learned returns R of both under the checkpoint's reward, and
`background_share`: the background's part of Z over the whole pool (each demonstration drawn with
probability M1 / M / K, each background trajectory M2 / M / S, as `gcl.sample_batch` draws them).
The training metric of the same name is this share over one minibatch. Needs the full checkpoint
(the cache of log q and the background set), not the light export.
"""

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from imarl_jax import checkpoint, gcl, train  # noqa: E402


def trajectory_returns(reward, obs, action, length):
    """R of trajectories [M, T, D] (rescaled observations) under a reward of rescaled inputs."""
    return np.asarray(jax.vmap(gcl.trajectory_sum)(reward(obs, action), length), np.float64)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", required=True)
    parser.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    parser.add_argument("--seed", type=int, default=0, help="seed index within the run")
    parser.add_argument("--temperatures", type=float, nargs="+", default=[1.0, 10.0, 100.0, 1000.0])
    args = parser.parse_args()
    config, states, _ = checkpoint.restore(args.run, args.step)
    state = jax.tree_util.tree_map(lambda x: x[args.seed], states)
    trainer = train.make_train(config)
    if state.gcl is None:
        sys.exit(f"{args.run}: not an IRL run (no GCL state)")
    reward = lambda obs, action: trainer.reward_fn(state.gcl.params, obs, action)  # noqa: E731

    demos, _ = trainer.demo_data().split()
    n = demos.obs.shape[2]
    flat = lambda x: jnp.swapaxes(x, 1, 2).reshape((-1,) + x.shape[1:2] + x.shape[3:])  # noqa: E731  [K*N, T, ...]
    demo_return = trajectory_returns(reward, flat(state.scaler.apply(demos.obs)), flat(demos.action),
                                     jnp.repeat(demos.length, n))
    background = state.gcl.background
    filled = int(background.filled)
    background_return = trajectory_returns(reward, flat(background.obs), flat(background.action),
                                           jnp.repeat(background.length, n))[:filled * n]
    log_q = np.asarray(state.gcl.log_q, np.float64)
    fixed = len(state.gcl.controllers)
    k = demos.obs.shape[0] * n
    start = trainer.demo_data().num_trajectories        # the background's first column
    m1, m2, m3 = config.gcl.demo_batch, config.gcl.background_batch, trainer.negative_batch
    log_alpha = np.asarray(gcl.pool_log_alpha(jnp.int32(filled), log_q.shape[0] - fixed, m1, m2, m3), np.float64)
    for temperature in args.temperatures:
        log_w = np.asarray(gcl.pooled_log_weights(jnp.asarray(log_alpha), jnp.asarray(log_q / temperature)),
                           np.float64)
        w_demo, w_background = log_w[:k], log_w[start:start + filled * n]
        # (with negatives, their M3 draws are left out of the share: demonstrations against background)
        terms_demo = np.log(m1 / (m1 + m2) / k) + w_demo + demo_return
        terms_background = np.log(m2 / (m1 + m2) / (filled * n)) + w_background + background_return
        share = np.exp(np.logaddexp.reduce(terms_background)
                       - np.logaddexp.reduce(np.concatenate([terms_demo, terms_background])))
        print(json.dumps({"run": args.run, "step": int(np.asarray(state.env_steps)), "temperature": temperature,
                          "log_w_demo_median": float(np.median(w_demo)),
                          "log_w_background_median": float(np.median(w_background)),
                          "log_w_gap": float(np.median(w_background) - np.median(w_demo)),
                          "demo_return": float(demo_return.mean()), "background_return": float(background_return.mean()),
                          "background_share": float(share)}))


if __name__ == "__main__":
    main()
