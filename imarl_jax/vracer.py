"""V-RACER with Remember-and-Forget Experience Replay (Novati & Koumoutsakos 2019), SPEC 3 and 4.

One update: sample B time steps with all N agents, evaluate the network, take one Adam step on the
summed per-(t, agent) losses below, write V, V-tbc, rho, the near/far flag and the current policy
back to the sampled entries, and advance the ReF-ER schedules. Gradients (as losses to minimise):
- value:  0.5 (Vtbc_t - V)^2 with Vtbc_t = V + min(1, rho)(Qret_t - V) held fixed;
- policy: -beta (Qret_t - V) rho, only for near-policy samples (1/c < rho < c);
- penalty: (1 - beta) KL(mu || pi), always;
- optional, not in SPEC (`vracer.mean_penalty` lambda, default 0): lambda sum_a max(0, |m_a - centre| /
  half_range - 1)^2, which pulls a clipped normal's mean back towards the box: far outside it the
  boundary mass is ~1 and the log-density has almost no gradient left (RESULTS, session 14);
- optional, not in SPEC (`vracer.value_warmup` K, default 0): for the first K updates the policy
  term is off and the penalty weighs KL(mu || pi) fully (beta = 0 in the loss; the ReF-ER schedule
  runs on), so the value fits the current policy before that policy follows its advantages: a
  behaviour-cloned start otherwise takes its first steps on an untrained value (RESULTS, session 35:
  on Hopper the clone still fell once the policy moved; the learned reward, not the value, did it).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from imarl_jax import distributions, replay


@struct.dataclass
class HParams:
    """Numeric hyper-parameters as traced leaves: a sweep over them is a vmap, not a recompile."""
    gamma: jax.Array
    learning_rate: jax.Array
    cutoff: jax.Array
    target_off_policy: jax.Array
    beta: jax.Array
    annealing: jax.Array
    mean_penalty: jax.Array  # lambda of the optional mean-outside-the-box loss (0: off)
    reward_scale: jax.Array  # factor on the rewards replay stores (1: off); applied by train.py
    reward_offset: jax.Array  # added to those rewards before the factor (0: off); applied by train.py
    value_warmup: jax.Array  # policy updates (from the first) that train the value only (0: off)

    @classmethod
    def from_config(cls, vracer_config) -> "HParams":
        c = vracer_config
        f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return cls(gamma=f(c.gamma), learning_rate=f(c.learning_rate), cutoff=f(c.cutoff),
                   target_off_policy=f(c.target_off_policy), beta=f(c.beta), annealing=f(c.annealing),
                   mean_penalty=f(c.mean_penalty), reward_scale=f(c.reward_scale),
                   reward_offset=f(c.reward_offset), value_warmup=f(c.value_warmup))


@struct.dataclass
class ReferState:
    beta: jax.Array
    cutoff: jax.Array
    learning_rate: jax.Array
    num_updates: jax.Array  # int32, policy updates so far (k)

    @classmethod
    def init(cls, hp: HParams) -> "ReferState":
        return cls(beta=hp.beta, cutoff=hp.cutoff, learning_rate=hp.learning_rate, num_updates=jnp.int32(0))


@struct.dataclass
class Policy:
    """Static description of the acting distribution (hashable pieces only)."""
    apply: Callable = struct.field(pytree_node=False)
    kind: str = struct.field(pytree_node=False)
    low: float = struct.field(pytree_node=False)
    high: float = struct.field(pytree_node=False)
    # Whether the loss has the mean-outside-the-box term at all; its lambda is traced
    # (`HParams.mean_penalty`), so a sweep over it is one program.
    penalises_mean: bool = struct.field(pytree_node=False, default=False)


def mean_outside_box(policy: Policy, mean: jax.Array) -> jax.Array:
    """sum_a max(0, |m_a - centre| / half_range - 1)^2 [...]: zero while the mean is inside the box."""
    centre, half = 0.5 * (policy.high + policy.low), 0.5 * (policy.high - policy.low)
    excess = jnp.maximum(0.0, jnp.abs(mean - centre) / half - 1.0)
    return jnp.sum(excess * excess, axis=-1)


def std_in_half_widths(policy: Policy, std: jax.Array) -> jax.Array:
    """The policy std in half-widths of the box (the squashed normal's std lives before the tanh,
    where a u-std of sigma near u = 0 is sigma half-widths of action)."""
    return std if policy.kind == "squashed_normal" else std / (0.5 * (policy.high - policy.low))


def saturation(policy: Policy, mean: jax.Array, std: jax.Array, weight: jax.Array) -> dict:
    """The fraction of mean-action components on a bound of the box and the mean std in
    half-widths, over samples [..., A] weighted by `weight` [...]. Both high: a bang-bang policy,
    whose clipped-normal mean outside the box has almost no gradient left (RESULTS, session 14)."""
    action = distributions.mode(policy.kind, mean, policy.low, policy.high)
    at_bound = ((action <= policy.low) | (action >= policy.high)).mean(axis=-1)
    std = std_in_half_widths(policy, std).mean(axis=-1)
    total = jnp.maximum(weight.sum(), 1e-12)
    return {"mean_at_bound": jnp.sum(weight * at_bound) / total, "policy_std": jnp.sum(weight * std) / total}


def schedules(hp: HParams, num_updates: jax.Array) -> tuple[jax.Array, jax.Array]:
    """eta_k = eta0 / (1 + A k), c_k = c0 / (1 + A k)."""
    decay = 1.0 + hp.annealing * num_updates.astype(jnp.float32)
    return hp.learning_rate / decay, hp.cutoff / decay


def next_beta(beta, learning_rate, off_policy_fraction, target_off_policy):
    """ReF-ER penalty coefficient: drift towards 0 while too much of replay is far-policy."""
    shrunk = (1.0 - learning_rate) * beta
    return jnp.where(off_policy_fraction > target_off_policy, shrunk, shrunk + learning_rate)


def sample_losses(params, policy: Policy, batch: replay.Batch, gamma, beta, cutoff, log_rho_clip: float,
                  mean_penalty=0.0):
    """Per-(t, agent) losses [B, N] and the quantities written back to replay."""
    value, mean, std = policy.apply(params, batch.obs)
    log_pi = distributions.log_prob(policy.kind, batch.action, mean, std, policy.low, policy.high)
    log_mu = distributions.log_prob(policy.kind, batch.action, batch.mu_mean, batch.mu_std, policy.low, policy.high)
    rho = jnp.exp(jnp.clip(log_pi - log_mu, -log_rho_clip, log_rho_clip))
    rho_fixed = jax.lax.stop_gradient(rho)
    value_fixed = jax.lax.stop_gradient(value)
    next_vtbc = jnp.where(batch.bootstrap_own[:, None], value_fixed, batch.next_vtbc)
    q_ret = batch.reward + gamma * next_vtbc
    vtbc = value_fixed + jnp.minimum(1.0, rho_fixed) * (q_ret - value_fixed)
    near = (rho_fixed > 1.0 / cutoff) & (rho_fixed < cutoff)
    value_loss = 0.5 * (vtbc - value) ** 2
    policy_loss = -jnp.where(near, beta * (q_ret - value_fixed) * rho, 0.0)
    penalty = (1.0 - beta) * distributions.kl(policy.kind, batch.mu_mean, batch.mu_std, mean, std,
                                              policy.low, policy.high)
    if policy.penalises_mean:
        penalty = penalty + mean_penalty * mean_outside_box(policy, mean)
    aux = {"value": value_fixed, "vtbc": vtbc, "rho": rho_fixed, "far": ~near,
           "pi_mean": jax.lax.stop_gradient(mean), "pi_std": jax.lax.stop_gradient(std)}
    return value_loss + policy_loss + penalty, aux


def gradient_step(params, opt_state, refer: ReferState, batch: replay.Batch, hp: HParams, policy: Policy,
                  optimizer: optax.GradientTransformation, log_rho_clip: float, with_loss: bool = True):
    """Loss, gradient and Adam step on one minibatch; returns (params, opt_state, loss, aux).
    With `with_loss` false the loss is None: XLA then drops its sum (on a GPU, about 3 kernels of
    an update's 27: training sums it for one update per iteration)."""
    # During the value warm-up beta is 0 in the loss: no policy term, the full KL to the behaviour.
    beta = jnp.where(refer.num_updates.astype(jnp.float32) < hp.value_warmup, 0.0, refer.beta)

    def loss_fn(p):
        losses, aux = sample_losses(p, policy, batch, hp.gamma, beta, refer.cutoff, log_rho_clip,
                                     hp.mean_penalty)
        return jnp.sum(losses), aux  # summed over the B x N samples of the minibatch

    if with_loss:
        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    else:
        grads, aux = jax.grad(loss_fn, has_aux=True)(params)
        loss = None
    direction, opt_state = optimizer.update(grads, opt_state, params)
    params = jax.tree_util.tree_map(lambda p, d: p - refer.learning_rate * d, params, direction)
    return params, opt_state, loss, aux


def next_refer(refer: ReferState, hp: HParams, mem: replay.ReplayMemory) -> ReferState:
    """The ReF-ER schedules after one more update (beta from replay's far fraction)."""
    num_updates = refer.num_updates + 1
    learning_rate, cutoff = schedules(hp, num_updates)
    beta = next_beta(refer.beta, learning_rate, mem.off_policy_fraction(), hp.target_off_policy)
    return ReferState(beta=beta, cutoff=cutoff, learning_rate=learning_rate, num_updates=num_updates)


def update(params, opt_state, mem: replay.ReplayMemory, refer: ReferState, index: replay.Draw, hp: HParams,
           policy: Policy, optimizer: optax.GradientTransformation, log_rho_clip: float, with_loss: bool = True):
    """One V-RACER/ReF-ER policy update on the minibatch `index` (`replay.draw`); returns (params,
    opt_state, mem, refer, loss), the loss None unless `with_loss`."""
    batch = replay.gather(mem, index)
    params, opt_state, loss, aux = gradient_step(params, opt_state, refer, batch, hp, policy, optimizer,
                                                 log_rho_clip, with_loss)
    mem = replay.write_back(mem, batch, aux["value"], aux["vtbc"], aux["rho"], aux["far"],
                            aux["pi_mean"], aux["pi_std"])
    return params, opt_state, mem, next_refer(refer, hp, mem), loss


def make_optimizer(config) -> optax.GradientTransformation:
    """Adam's direction only; the (annealed, traced) learning rate is applied by `update`."""
    return optax.scale_by_adam(b1=config.adam_b1, b2=config.adam_b2, eps=config.adam_eps)
