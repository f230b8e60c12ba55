"""Diagonal action distributions over a box [low, high]^A, parameterised by (mean, std).

All functions act on the last axis (action dimensions) and sum over it, so they broadcast over any
leading (batch, agent) axes. Kinds:
- "normal": the plain Gaussian (the environment clips what it receives);
- "clipped_normal": sample N(m, s) then clip into the box; a value on a bound carries the Gaussian
  tail mass beyond it, so the density is a mixture of a continuous part and two point masses;
- "squashed_normal": a = centre + half_range * tanh(u), u ~ N(m, s).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.scipy.special import log_ndtr, ndtr

KINDS = ("normal", "clipped_normal", "squashed_normal")
_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def _normal_log_density(x, mean, std):
    z = (x - mean) / std
    return -0.5 * z * z - jnp.log(std) - _LOG_SQRT_2PI


def sample(kind: str, key: jax.Array, mean: jax.Array, std: jax.Array, low: float, high: float) -> jax.Array:
    u = mean + std * jax.random.normal(key, mean.shape, mean.dtype)
    if kind == "normal":
        return u
    if kind == "clipped_normal":
        return jnp.clip(u, low, high)
    if kind == "squashed_normal":
        return _squash(u, low, high)
    raise ValueError(f"unknown distribution {kind!r}")


def mode(kind: str, mean: jax.Array, low: float, high: float) -> jax.Array:
    """The deterministic action used for evaluation (the policy mean, mapped into the box)."""
    if kind == "squashed_normal":
        return _squash(mean, low, high)
    return jnp.clip(mean, low, high)


def log_prob(kind: str, action: jax.Array, mean: jax.Array, std: jax.Array, low: float, high: float) -> jax.Array:
    """Log density (clipped normal: w.r.t. Lebesgue inside plus point masses on the bounds)."""
    if kind == "normal":
        return jnp.sum(_normal_log_density(action, mean, std), axis=-1)
    if kind == "clipped_normal":
        inside = _normal_log_density(action, mean, std)
        below = log_ndtr((low - mean) / std)          # mass beyond the lower bound
        above = log_ndtr((mean - high) / std)         # mass beyond the upper bound
        value = jnp.where(action <= low, below, jnp.where(action >= high, above, inside))
        return jnp.sum(value, axis=-1)
    if kind == "squashed_normal":
        half = 0.5 * (high - low)
        y = jnp.clip((action - 0.5 * (high + low)) / half, -1 + 1e-6, 1 - 1e-6)
        u = jnp.arctanh(y)
        log_jacobian = jnp.log(half) + jnp.log1p(-y * y)  # da/du = half (1 - tanh^2 u)
        return jnp.sum(_normal_log_density(u, mean, std) - log_jacobian, axis=-1)
    raise ValueError(f"unknown distribution {kind!r}")


def kl(kind: str, mean_p, std_p, mean_q, std_q, low: float, high: float) -> jax.Array:
    """KL(p || q) between two distributions of the same kind, summed over action dimensions."""
    if kind in ("normal", "squashed_normal"):
        # A bijection (tanh squashing) leaves the KL divergence unchanged.
        return jnp.sum(_normal_kl(mean_p, std_p, mean_q, std_q), axis=-1)
    if kind == "clipped_normal":
        return jnp.sum(_clipped_normal_kl(mean_p, std_p, mean_q, std_q, low, high), axis=-1)
    raise ValueError(f"unknown distribution {kind!r}")


def _normal_kl(m1, s1, m2, s2):
    return jnp.log(s2 / s1) + (s1 * s1 + (m1 - m2) ** 2) / (2 * s2 * s2) - 0.5


def _clipped_normal_kl(m1, s1, m2, s2, low, high):
    """Exact KL of two clipped normals: the two point masses plus the Gaussian part inside.

    Inside [low, high] the log-ratio is quadratic in x, so its expectation needs only the
    truncated zeroth, first and second moments of N(m1, s1)."""
    alpha, beta = (low - m1) / s1, (high - m1) / s1
    pdf = lambda z: jnp.exp(-0.5 * z * z - _LOG_SQRT_2PI)  # noqa: E731
    mass = jnp.clip(ndtr(beta) - ndtr(alpha), 0.0, 1.0)
    m_first = s1 * (pdf(alpha) - pdf(beta))                         # int (x - m1) p1
    m_second = s1 * s1 * (mass + alpha * pdf(alpha) - beta * pdf(beta))  # int (x - m1)^2 p1
    delta = m1 - m2
    inside = (mass * jnp.log(s2 / s1) - m_second / (2 * s1 * s1)
              + (m_second + 2 * delta * m_first + delta * delta * mass) / (2 * s2 * s2))
    log_p_low, log_q_low = log_ndtr(alpha), log_ndtr((low - m2) / s2)
    log_p_high, log_q_high = log_ndtr(-beta), log_ndtr((m2 - high) / s2)
    bounds = jnp.exp(log_p_low) * (log_p_low - log_q_low) + jnp.exp(log_p_high) * (log_p_high - log_q_high)
    return inside + bounds


def _squash(u, low, high):
    return 0.5 * (high + low) + 0.5 * (high - low) * jnp.tanh(u)
