"""Behaviour cloning: a start for the IRL policy fitted to the demonstrations (`gcl.bc_steps`).

Not in SPEC 5, where the policy starts at the box centre. On Walker2d the IRL policy never finds
the demonstrated gait from there (RESULTS, sessions 31-32), while the expert keeps its gait on the
learned reward: a start near the demonstrations separates "the reward does not hold a gait" from
"the policy never reaches one". Everything here is a pure function of the demonstrations and a key,
so it runs inside the vmapped initialisation, one clone per seed.

The observation scaling is the demonstrations' own (mean and std over their valid steps), kept for
the whole run: the cloned policy learned with it. By default only the mean is fitted (least squares
on the policy's mode, the action it takes without noise): demonstrations of an expert's mean action
carry no exploration noise, and a maximum-likelihood std would shrink to the cloning error. With
`fit_std` the whole distribution is fitted by maximum likelihood instead.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax

from imarl_jax import distributions


def valid_mask(length: jax.Array, obs: jax.Array) -> jax.Array:
    """[K, T, N]: True at the steps t < length[k] of episode k."""
    k, t, n = obs.shape[:3]
    return jnp.broadcast_to((jnp.arange(t)[None, :] < length[:, None])[:, :, None], (k, t, n))


def observation_moments(obs: jax.Array, length: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per-dimension mean and std over the valid steps of every episode and agent (two passes, as
    `replay.observation_moments`; a constant feature keeps its scale)."""
    mask = valid_mask(length, obs)[..., None]
    count = jnp.maximum(jnp.sum(mask), 1)
    mean = jnp.sum(jnp.where(mask, obs, 0.0), axis=(0, 1, 2)) / count
    std = jnp.sqrt(jnp.sum(jnp.where(mask, (obs - mean) ** 2, 0.0), axis=(0, 1, 2)) / count)
    return mean, jnp.where(std < 1e-6, 1.0, std)


def sample_steps(key: jax.Array, length: jax.Array, num_steps: int, num_agents: int, batch: int):
    """`batch` (episode, step, agent) indices, uniform over the valid steps: an episode in proportion
    to its length, then a step below it and any agent."""
    k_episode, k_step, k_agent = jax.random.split(key, 3)
    lengths = length.astype(jnp.float32)
    episode = jax.random.categorical(k_episode, jnp.log(lengths), shape=(batch,))
    step = jnp.floor(jax.random.uniform(k_step, (batch,)) * lengths[episode]).astype(jnp.int32)
    step = jnp.minimum(step, jnp.minimum(length[episode], num_steps) - 1)  # u -> 1 in float32
    agent = jax.random.randint(k_agent, (batch,), 0, num_agents)
    return episode, step, agent


def clone(apply, kind: str, low: float, high: float, params: Any, obs: jax.Array, action: jax.Array,
          length: jax.Array, key: jax.Array, steps: int, batch: int, learning_rate: float,
          fit_std: bool = False) -> tuple[Any, tuple[jax.Array, jax.Array], jax.Array]:
    """Adam on minibatches of demonstrated (observation, action) pairs, from `params`.

    apply: the policy-value network, (params, scaled obs) -> (value, mean, std). obs [K, T, N, D],
    action [K, T, N, A] raw; length [K]. Returns (params, (mean, std) of the observation scaling,
    the loss of the last minibatch)."""
    mean, std = observation_moments(obs, length)
    optimizer = optax.adam(learning_rate)

    def loss_fn(p, o, a):
        _, mu, sigma = apply(p, (o - mean) / std)
        if fit_std:
            return -jnp.mean(distributions.log_prob(kind, a, mu, sigma, low, high))
        return jnp.mean((distributions.mode(kind, mu, low, high) - a) ** 2)

    def step(carry, k):
        p, opt_state = carry
        e, t, n = sample_steps(k, length, obs.shape[1], obs.shape[2], batch)
        loss, grads = jax.value_and_grad(loss_fn)(p, obs[e, t, n], action[e, t, n])
        updates, opt_state = optimizer.update(grads, opt_state, p)
        return (optax.apply_updates(p, updates), opt_state), loss

    (params, _), losses = jax.lax.scan(step, (params, optimizer.init(params)), jax.random.split(key, steps))
    return params, (mean, std), losses[-1]
