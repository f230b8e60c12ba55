"""The policy-value network of V-RACER and the bounded reward network of GCL (SPEC 3 and 5).

Both are small softplus MLPs applied independently to every agent (the leading axes are batch).
Output layers start with weights scaled by `output_scale` (x 0.001), so the initial policy is
the box centre with std ~ sigma0, the initial value is ~0 and the initial reward is ~0.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


def _scaled_init(scale: float):
    base = nn.initializers.lecun_normal()
    return lambda key, shape, dtype=jnp.float32: scale * base(key, shape, dtype)


class MLP(nn.Module):
    widths: Sequence[int]

    @nn.compact
    def __call__(self, x):
        for width in self.widths:
            x = nn.softplus(nn.Dense(width)(x))
        return x


class NeighbourEncoder(nn.Module):
    """Swarm observation [..., F K] (feature-major: K values of feature 1, then of feature 2, ...)
    -> [..., widths[-1]]: one MLP shared by the K neighbours, averaged over them (Deep Sets).

    Why: the zone model that makes the demonstrations is a sum over neighbours of a function of
    each one's relative position and heading; a plain MLP on the 5 K distance-sorted features has
    to learn that function once per rank (RESULTS, session 14)."""
    features: int                     # per neighbour (5 on the swarm)
    widths: Sequence[int] = (64, 64)

    @nn.compact
    def __call__(self, obs):
        k = obs.shape[-1] // self.features
        per_neighbour = jnp.swapaxes(obs.reshape(obs.shape[:-1] + (self.features, k)), -1, -2)  # [..., K, F]
        return jnp.mean(MLP(self.widths)(per_neighbour), axis=-2)


def policy_head(out, act_dim: int, action_low: float, action_high: float, initial_std: float,
                max_std: float | None = None) -> tuple[jax.Array, jax.Array]:
    """The last layer's units [..., 2 A] -> (mean [..., A], std [..., A]) of PolicyValue."""
    mean = out[..., :act_dim] + 0.5 * (action_low + action_high)
    x = out[..., act_dim:]
    # 2 sigma0 * 0.5 (x + sqrt(1 + x^2)) is sigma0 at x = 0, positive and ~linear for large x.
    std = 2 * initial_std * 0.5 * (x + jnp.sqrt(1 + x * x))
    if max_std is not None:  # a hard cap: past it the gradient moves the mean only
        std = jnp.minimum(std, max_std)
    return mean, std


class PolicyValue(nn.Module):
    """obs [..., D] -> (value [...], mean [..., A], std [..., A]). With `neighbour_features` F > 0
    the observation first goes through a `NeighbourEncoder` of `encoder_widths`. With `separate_value`
    (not in SPEC 3) V comes from a second encoder and MLP of the same shapes: the value loss then has
    no gradient on the policy's layers (measured on Walker2d's IRL, RESULTS session 40: it did not
    stop the policy's fall, which the learned reward causes)."""
    act_dim: int
    action_low: float   # the box whose centre offsets the mean (for the squashed normal: u's, [-1, 1])
    action_high: float
    initial_std: float  # sigma0 in the units of the mean
    max_std: float | None = None  # a cap on the std, same units (None: unbounded)
    widths: Sequence[int] = (128, 128)
    output_scale: float = 1e-3
    neighbour_features: int = 0
    encoder_widths: Sequence[int] = (64, 64)
    separate_value: bool = False

    @nn.compact
    def __call__(self, obs):
        features = obs
        if self.neighbour_features:
            features = NeighbourEncoder(self.neighbour_features, self.encoder_widths)(obs)
        h = MLP(self.widths)(features)
        v = 0 if self.separate_value else 1  # output units for V in the shared head
        out = nn.Dense(v + 2 * self.act_dim, kernel_init=_scaled_init(self.output_scale))(h)
        if self.separate_value:
            if self.neighbour_features:
                obs = NeighbourEncoder(self.neighbour_features, self.encoder_widths, name="value_encoder")(obs)
            h_value = MLP(self.widths, name="value_mlp")(obs)
            value = nn.Dense(1, kernel_init=_scaled_init(self.output_scale), name="value_head")(h_value)[..., 0]
        else:
            value = out[..., 0]
        mean, std = policy_head(out[..., v:], self.act_dim, self.action_low, self.action_high,
                                self.initial_std, self.max_std)
        return value, mean, std


class Reward(nn.Module):
    """features [..., D] -> reward in (-0.5, 0.5): sigmoid(x) - 0.5, ~0 at initialisation.
    With `neighbour_features` F > 0 the first `encoded_dim` features (the swarm observation) go
    through a `NeighbourEncoder`; the rest (the action of a state-action reward) join after it.
    With `absorbing` (DAC, Kostrikov et al. 2019) the MLP reads one more feature, 1 only in the
    absorbing state that follows a termination (`absorbing_state=True`: the features are zeros)."""
    widths: Sequence[int] = (64, 64)
    output_scale: float = 1e-3
    neighbour_features: int = 0
    encoded_dim: int = 0
    encoder_widths: Sequence[int] = (64, 64)
    absorbing: bool = False

    @nn.compact
    def __call__(self, x, absorbing_state: bool = False):
        if absorbing_state:
            x = jnp.zeros_like(x)
        if self.neighbour_features:
            encoded = NeighbourEncoder(self.neighbour_features, self.encoder_widths)(x[..., :self.encoded_dim])
            x = jnp.concatenate([encoded, x[..., self.encoded_dim:]], axis=-1)
        if self.absorbing:
            flag = jnp.full(x.shape[:-1] + (1,), 1.0 if absorbing_state else 0.0, x.dtype)
            x = jnp.concatenate([x, flag], axis=-1)
        h = MLP(self.widths)(x)
        out = nn.Dense(1, kernel_init=_scaled_init(self.output_scale))(h)[..., 0]
        return jax.nn.sigmoid(out) - 0.5
