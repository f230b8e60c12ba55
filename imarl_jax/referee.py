"""Gymnasium as referee for the MJX tasks: parity of one trajectory, and policy returns.

`parity` steps an MJX task and Gymnasium's own CPU environment (float64 MuJoCo) from the same
qpos and qvel with the same actions and reports the worst disagreement in observation, reward
and termination. `gymnasium_returns` rolls a policy out in Gymnasium itself: an independent check
that what was learned in MJX holds in the standard simulator.
"""

from __future__ import annotations

import functools
import warnings
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

GYMNASIUM_IDS = {"swimmer": "Swimmer-v4", "hopper": "Hopper-v4", "walker2d": "Walker2d-v4"}


def make_gymnasium(gym_id: str):
    """The raw (unwrapped) Gymnasium-v4 environment, without the deprecation chatter of v4."""
    import gymnasium

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return gymnasium.make(gym_id)


@functools.lru_cache(maxsize=None)
def _rollout(env):
    """One compiled program per environment: reset to (qpos, qvel), then a scan of `step`."""
    @jax.jit
    def rollout(qpos, qvel, actions):
        state, obs = env.state_from(qpos, qvel)

        def one(state, action):
            state, obs, reward, terminated, _, _ = env.step(state, action[None])
            return state, (obs[0], reward[0], terminated[0])

        _, (obs_t, reward, terminated) = jax.lax.scan(one, state, actions)
        return jnp.concatenate([obs, obs_t]), reward, terminated

    return rollout


def parity(env, steps: int = 100, seed: int = 0, action_scale: float = 0.5) -> dict:
    """Worst errors over `steps` steps from a noisy v4 reset, uniform actions in +-action_scale.

    Returns `obs` (max over steps of |mjx - gym| / (1 + max |gym|)), `reward` (max absolute
    error), `termination_mismatches` (steps whose terminated flags differ) and
    `first_termination` (Gymnasium's, or None). The MJX side is one compiled scan."""
    reference = make_gymnasium(GYMNASIUM_IDS[env.name]).unwrapped
    reference.reset(seed=seed)
    rng = np.random.default_rng(seed)
    s = env.reset_noise_scale
    qpos = reference.init_qpos + rng.uniform(-s, s, reference.model.nq)
    qvel = reference.init_qvel + rng.uniform(-s, s, reference.model.nv)
    actions = rng.uniform(-action_scale, action_scale, (steps, env.act_dim))
    reference.set_state(qpos, qvel)
    g_obs = [reference._get_obs()]
    g_reward, g_terminated = [], []
    for action in actions:
        o, r, terminated, _, _ = reference.step(action)
        g_obs.append(o)
        g_reward.append(r)
        g_terminated.append(terminated)

    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    obs, reward, terminated = (np.asarray(x) for x in _rollout(env)(f32(qpos), f32(qvel), f32(actions)))
    g_obs = np.asarray(g_obs)
    obs_error = np.abs(obs.astype(np.float64) - g_obs).max(axis=1) / (1.0 + np.abs(g_obs).max(axis=1))
    first = int(np.argmax(g_terminated)) if any(g_terminated) else None
    return {"obs": float(obs_error.max()), "reward": float(np.abs(reward - np.asarray(g_reward)).max()),
            "termination_mismatches": int(np.sum(terminated != np.asarray(g_terminated))),
            "first_termination": first}


def gymnasium_returns(act: Callable[[np.ndarray], np.ndarray], gym_id: str, episodes: int, seed: int = 0
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(returns, lengths) of `episodes` episodes of `act(obs) -> action` in Gymnasium itself (v4
    TimeLimit of 1000 steps, episodes end at termination as in Gymnasium)."""
    env = make_gymnasium(gym_id)
    returns, lengths = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        total, steps, done = 0.0, 0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(np.asarray(act(obs), np.float64))
            total += float(reward)
            steps += 1
            done = terminated or truncated
        returns.append(total)
        lengths.append(steps)
    return np.asarray(returns), np.asarray(lengths)
