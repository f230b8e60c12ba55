"""The policy-value network of V-RACER and the bounded reward network of GCL (SPEC 3 and 5).

Both are small softplus MLPs applied independently to every agent (the leading axes are batch).
Output layers start with weights scaled by `output_scale` (x 0.001), so the initial policy is
the box centre with std ~ sigma0, the initial value is ~0 and the initial reward is ~0.
"""

from __future__ import annotations

from typing import Callable, Mapping, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


def _scaled_init(scale: float):
    base = nn.initializers.lecun_normal()
    return lambda key, shape, dtype=jnp.float32: scale * base(key, shape, dtype)


class FoldedDense(nn.Module):
    """nn.Dense with its bias kept as the last row of the kernel [in + 1, out], applied to [x, 1].
    The same function, and with the same name the same initial values (the bias row starts at 0).
    Why: the kernel's gradient gemm then gives the bias gradient too, so a gradient step has no
    separate bias reduction (the swarm policy's gradient step on an H100: 27 kernels and 56.4 us
    against 33 and 64.9 us; RESULTS session 53)."""
    features: int
    kernel_init: Callable = nn.initializers.lecun_normal()

    @nn.compact
    def __call__(self, x):
        def init(key, shape, dtype=jnp.float32):
            weights = self.kernel_init(key, (shape[0] - 1, shape[1]), dtype)
            return jnp.concatenate([weights, jnp.zeros((1, shape[1]), dtype)], axis=0)
        kernel = self.param("kernel", init, (x.shape[-1] + 1, self.features))
        return jnp.concatenate([x, jnp.ones(x.shape[:-1] + (1,), x.dtype)], axis=-1) @ kernel


def dense(features: int, folded_bias: bool, name: str | None = None, **kwargs) -> nn.Module:
    return FoldedDense(features, name=name, **kwargs) if folded_bias else nn.Dense(features, name=name, **kwargs)


def fold_biases(flat: Mapping[str, np.ndarray], target: Mapping[str, tuple]) -> dict[str, np.ndarray]:
    """A flattened ("a/b/kernel") tree of nn.Dense layers, leading batch axes allowed, with each
    `X/kernel` [..., in, out] and `X/bias` [..., out] pair folded into one `X/kernel` [..., in + 1,
    out] where `target` (key -> shape) holds a folded kernel there: parameters or Adam moments of
    a network without `networks.folded_bias` for one with it (the same function)."""
    out = dict(flat)
    for key, value in flat.items():
        if not key.endswith("/kernel"):
            continue
        bias = key[:-len("kernel")] + "bias"
        want = target.get(key)
        if (bias in flat and bias not in target and want is not None
                and tuple(want[-2:]) == (np.shape(value)[-2] + 1, np.shape(value)[-1])):
            out[key] = np.concatenate([np.asarray(value), np.asarray(flat[bias])[..., None, :]], axis=-2)
            del out[bias]
    return out


class MLP(nn.Module):
    widths: Sequence[int]
    folded_bias: bool = False

    @nn.compact
    def __call__(self, x):
        for i, width in enumerate(self.widths):
            x = nn.softplus(dense(width, self.folded_bias, name=f"Dense_{i}")(x))
        return x


class NeighbourEncoder(nn.Module):
    """Swarm observation [..., F K] (feature-major: K values of feature 1, then of feature 2, ...)
    -> [..., widths[-1]]: one MLP shared by the K neighbours, averaged over them (Deep Sets).

    Why: the zone model that makes the demonstrations is a sum over neighbours of a function of
    each one's relative position and heading; a plain MLP on the 5 K distance-sorted features has
    to learn that function once per rank (RESULTS, session 14)."""
    features: int                     # per neighbour (5 on the swarm)
    widths: Sequence[int] = (64, 64)
    folded_bias: bool = False

    @nn.compact
    def __call__(self, obs):
        k = obs.shape[-1] // self.features
        per_neighbour = jnp.swapaxes(obs.reshape(obs.shape[:-1] + (self.features, k)), -1, -2)  # [..., K, F]
        return jnp.mean(MLP(self.widths, self.folded_bias)(per_neighbour), axis=-2)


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
    stop the policy's fall, which the learned reward causes). With `folded_bias` every layer is a
    `FoldedDense`: the same function, fewer kernels per gradient step."""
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
    folded_bias: bool = False

    @nn.compact
    def __call__(self, obs):
        fold = self.folded_bias
        features = obs
        if self.neighbour_features:
            features = NeighbourEncoder(self.neighbour_features, self.encoder_widths, fold,
                                        name="NeighbourEncoder_0")(obs)
        h = MLP(self.widths, fold, name="MLP_0")(features)
        v = 0 if self.separate_value else 1  # output units for V in the shared head
        out = dense(v + 2 * self.act_dim, fold, name="Dense_0", kernel_init=_scaled_init(self.output_scale))(h)
        if self.separate_value:
            if self.neighbour_features:
                obs = NeighbourEncoder(self.neighbour_features, self.encoder_widths, fold, name="value_encoder")(obs)
            h_value = MLP(self.widths, fold, name="value_mlp")(obs)
            value = dense(1, fold, name="value_head", kernel_init=_scaled_init(self.output_scale))(h_value)[..., 0]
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
