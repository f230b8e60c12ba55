"""Can a reward-sized network tell two swarm behaviours apart from one fish's local observation?

    python benchmarks/swarm_separability.py --a data/swarm_milling.npz --b runs/school.npz

Trains a logistic classifier with the reward network's shape (2 x 64 softplus) on single steps of
single fish (file A against file B, the first 100 steps of every episode dropped as transients),
on the whole observation, observation and action, and each feature group of the swarm observation,
and reports the per-step accuracy on held-out episodes (the last 20% of each file). A behaviour
that such a classifier separates at ~100% is one a state-only learned reward can represent; if
GCL's reward still scores both alike, the limit is the reward learning, not the reward's input.
Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
import optax

from imarl_jax import demos

# Feature-major swarm observation (envs/swarm.py): 7 neighbours x [kernel, bearing azimuth,
# bearing polar, heading azimuth, heading polar].
GROUPS = {"observation": slice(0, 35), "kernel": slice(0, 7), "bearings": slice(7, 21), "headings": slice(21, 35)}


def _steps(data, episodes: np.ndarray, columns: slice, with_action: bool) -> np.ndarray:
    x = data.obs[episodes, 100:][..., columns]
    if with_action:
        x = np.concatenate([x, data.actions[episodes, 100:]], axis=-1)
    return x.reshape(-1, x.shape[-1])


def _mlp_init(key, sizes):
    params = []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        key, sub = jax.random.split(key)
        params.append((jax.random.normal(sub, (fan_in, fan_out)) / np.sqrt(fan_in), jnp.zeros(fan_out)))
    return params


def _mlp(params, x):
    for w, b in params[:-1]:
        x = jax.nn.softplus(x @ w + b)
    return (x @ params[-1][0] + params[-1][1])[:, 0]


def held_out_accuracy(a_train, a_test, b_train, b_test, steps: int, seed: int) -> tuple[float, float]:
    """(accuracy on held-out A steps, on held-out B steps) of a classifier trained on balanced batches."""
    both = np.concatenate([a_train, b_train])
    mean, std = both.mean(0), both.std(0) + 1e-6
    norm = lambda x: jnp.asarray((x - mean) / std, jnp.float32)  # noqa: E731
    params = _mlp_init(jax.random.PRNGKey(seed), [a_train.shape[1], 64, 64, 1])
    optimizer = optax.adam(1e-3)
    opt_state = optimizer.init(params)

    def loss(params, xa, xb):  # A is the positive class
        return jnp.mean(jax.nn.softplus(-_mlp(params, xa))) + jnp.mean(jax.nn.softplus(_mlp(params, xb)))

    @jax.jit
    def update(params, opt_state, xa, xb):
        grads = jax.grad(loss)(params, xa, xb)
        updates, opt_state = optimizer.update(grads, opt_state)
        return optax.apply_updates(params, updates), opt_state

    rng = np.random.default_rng(seed)
    for _ in range(steps):
        params, opt_state = update(params, opt_state, norm(a_train[rng.integers(0, len(a_train), 512)]),
                                   norm(b_train[rng.integers(0, len(b_train), 512)]))
    accuracy = lambda x, positive: float(np.mean((np.asarray(_mlp(params, norm(x))) > 0) == positive))  # noqa: E731
    return accuracy(a_test, True), accuracy(b_test, False)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--a", required=True, help="episodes in the demonstration format (e.g. milling demos)")
    parser.add_argument("--b", required=True, help="episodes in the demonstration format (e.g. a learned policy)")
    parser.add_argument("--steps", type=int, default=3000, help="Adam steps of the classifier")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    a, b = demos.load(args.a), demos.load(args.b)
    split = lambda d: (np.arange(int(0.8 * d.obs.shape[0])), np.arange(int(0.8 * d.obs.shape[0]), d.obs.shape[0]))  # noqa: E731
    (a_tr, a_te), (b_tr, b_te) = split(a), split(b)
    cases = [("observation+action", GROUPS["observation"], True)] + [(g, c, False) for g, c in GROUPS.items()]
    result = {"a": args.a, "b": args.b, "a_episodes": int(a.obs.shape[0]), "b_episodes": int(b.obs.shape[0])}
    for name, columns, with_action in cases:
        acc_a, acc_b = held_out_accuracy(_steps(a, a_tr, columns, with_action), _steps(a, a_te, columns, with_action),
                                         _steps(b, b_tr, columns, with_action), _steps(b, b_te, columns, with_action),
                                         args.steps, args.seed)
        result[f"accuracy_{name}"] = [round(acc_a, 4), round(acc_b, 4)]
    print(json.dumps(result))


if __name__ == "__main__":
    main()
