"""How well can a network predict the demonstrator's action? A regression bound for imitation.

    python benchmarks/swarm_action_fit.py [--demos data/swarm_milling_24_neighbours.npz] [--width 256]
        [--depth 2] [--steps 4000] [--own-heading] [--seed 0]

Fits an MLP (softplus, the policy's activation) by least squares to the demonstrations' actions
from their observations (40 of 50 episodes; the rest held out), observations standardised by
their own moments, and reports the mean squared error of its prediction, clipped to the action
box, on both parts. With `--own-heading` the fish's own heading angles (cos and sin of its polar
angle and azimuth), which the observation leaves out, are appended to the input: does the
observation miss what the zone model uses? For scale: the action variance and the error floor
set by the demonstrator's own noise (its actions at the held-out states, drawn again with fresh
noise, against the recorded ones: twice the noise variance). If training and held-out errors
agree and sit far above that floor, the fit is limited by the network and its training, not by
the data or the observation. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from envs import swarm
from imarl_jax import demos as demo_files
from imarl_jax.networks import MLP


def own_heading_features(headings: np.ndarray) -> np.ndarray:
    """[..., 3] unit headings -> [..., 4]: cos, sin of the polar angle and of the azimuth."""
    theta = np.arccos(np.clip(headings[..., 2], -1.0, 1.0))
    phi = np.arctan2(headings[..., 1], headings[..., 0])
    return np.stack([np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi)], axis=-1)


def noise_floor(env: swarm.SwarmEnv, positions: np.ndarray, headings: np.ndarray, actions: np.ndarray,
                key: jax.Array) -> float:
    """MSE between recorded actions [K, T, N, 2] and the zone model's actions at the same states
    with fresh noise (clipped to the box, as recorded)."""
    def label(p, h, k):
        state = swarm.SwarmState(positions=p, headings=h, t=jnp.int32(0))
        return jnp.clip(env.expert_action(state, k), env.action_low, env.action_high)

    k, t = positions.shape[:2]
    keys = jax.random.split(key, k * t).reshape(k, t, -1)
    relabelled = jax.jit(jax.vmap(jax.vmap(label)))(jnp.asarray(positions), jnp.asarray(headings), keys)
    return float(np.mean((np.asarray(relabelled) - actions) ** 2))


class Regressor(nn.Module):
    widths: tuple
    act_dim: int

    @nn.compact
    def __call__(self, x):
        return nn.Dense(self.act_dim)(MLP(self.widths)(x))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--demos", default="data/swarm_milling_24_neighbours.npz")
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--depth", type=int, default=2)
    parser.add_argument("--steps", type=int, default=4000, help="Adam steps")
    parser.add_argument("--batch", type=int, default=4096, help="fish steps per Adam step")
    parser.add_argument("--learning-rate", type=float, default=1e-3)
    parser.add_argument("--own-heading", action="store_true", help="append the fish's own heading angles")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    data = demo_files.load(args.demos, env_name="swarm")
    num_neighbours = data.obs.shape[-1] // 5
    env = swarm.SwarmEnv(swarm.SwarmParams(num_fish=data.obs.shape[2], num_neighbours=num_neighbours))
    bound = env.action_high
    x = data.obs
    if args.own_heading:
        x = np.concatenate([x, own_heading_features(data.extras["headings"])], axis=-1)
    split = int(round(0.8 * data.num_episodes))
    flat = lambda a: a.reshape(-1, a.shape[-1])  # noqa: E731
    x_train, x_test = flat(x[:split]), flat(x[split:])
    y_train, y_test = flat(data.actions[:split]), flat(data.actions[split:])
    mean, std = x_train.mean(0), x_train.std(0) + 1e-6
    x_train, x_test = jnp.asarray((x_train - mean) / std), jnp.asarray((x_test - mean) / std)
    y_train, y_test = jnp.asarray(y_train), jnp.asarray(y_test)

    net = Regressor(widths=(args.width,) * args.depth, act_dim=y_train.shape[-1])
    key_init, key_data, key_noise = jax.random.split(jax.random.PRNGKey(args.seed), 3)
    params = net.init(key_init, x_train[:1])
    optimiser = optax.adam(args.learning_rate)
    opt_state = optimiser.init(params)
    # Fit in units of the half-width (unclipped: a clipped prediction has no gradient outside the box).
    fit = lambda p, xb, yb: jnp.mean((net.apply(p, xb) - yb / bound) ** 2)  # noqa: E731
    error = jax.jit(lambda p, xb, yb: jnp.mean((jnp.clip(net.apply(p, xb) * bound, -bound, bound) - yb) ** 2))

    @jax.jit
    def step(p, s, k):
        i = jax.random.randint(k, (args.batch,), 0, x_train.shape[0])
        grads = jax.grad(fit)(p, x_train[i], y_train[i])
        updates, s = optimiser.update(grads, s)
        return optax.apply_updates(p, updates), s

    start = time.time()
    for k in jax.random.split(key_data, args.steps):
        params, opt_state = step(params, opt_state, k)
    train_rows = min(x_train.shape[0], x_test.shape[0])  # the same number of rows as held out
    result = {
        "benchmark": "swarm_action_fit", "demos": args.demos, "num_neighbours": num_neighbours,
        "own_heading": args.own_heading, "widths": [args.width] * args.depth, "adam_steps": args.steps,
        "batch": args.batch, "seed": args.seed,
        "train_mse": float(error(params, x_train[:train_rows], y_train[:train_rows])),
        "heldout_mse": float(error(params, x_test, y_test)),
        "action_variance": float(np.mean(np.var(np.asarray(y_test), axis=0))),
        "noise_floor_mse": noise_floor(env, data.extras["positions"][split:], data.extras["headings"][split:],
                                       data.actions[split:], key_noise),
        "wall_s": round(time.time() - start, 1)}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
