"""Guided cost learning (Finn et al. 2016) for IMARL, SPEC 5.

Objects, all pure pytrees that live in the training state:
- `Controller`: the linear-Gaussian demonstration controller, a ~ N([1, s] W, sigma), fitted once
  by least squares on the (rescaled) demonstrations; its density is the policy's clipped normal.
- `BackgroundSet`: a FIFO ring of episodes (each N per-agent trajectories of T steps) with the
  policy snapshot that generated it. The set of 512 trajectories is `512 // N` episode slots.
- `log_q` cache [C + S, J]: log q_k(tau_j) = sum_t log pi_k(a_t | s_t) for every distribution k
  (row 0 the controller, row C + s the snapshot of slot s) and every trajectory j (the K*N
  fixed trajectories first, then slot s agent n at column K*N + s*N + n). An insert
  recomputes one row and one block of N columns: O(pool), not O(pool^2).
- Optional negatives (not in SPEC 5): episodes of behaviours known not to be the demonstrated one
  (a school when a mill was demonstrated). They are fixed trajectories after the demonstrations,
  with a controller of their own (row 1, C = 2), and M3 of them join every minibatch as samples
  of the partition function only. Z = integral of exp R(tau) may be estimated from samples of any
  proposal; these put samples where a reward that confuses the two behaviours is wrongly high.

One reward update samples M1 demonstration and M2 background trajectories (and M3 negatives) and
ascends
    L = mean_demo R(tau_i) - log( 1/M sum_j w_j exp(R(tau_j)) ),  R(tau) = sum_{t<T} r(s_t, a_t)
with inverse-linear pooling weights log w_j = -logsumexp_k(log alpha_k + log q_k(tau_j)), all in
log space (R reaches +-500 and log q reaches -1e4: an exp before the logsumexp would overflow).
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import optax
from flax import struct

from imarl_jax import distributions, replay


@struct.dataclass
class HParams:
    """Traced reward-learning hyper-parameters (a sweep over them is a vmap). The minibatch sizes
    are at most the config's `demo_batch` / `background_batch` (the static shapes): a smaller
    traced size masks the rest; `reward_every` is a multiple of the config's interval."""
    learning_rate: jax.Array
    weight_temperature: jax.Array  # log q is divided by this in the weights (1: exact pooling)
    reward_every: jax.Array        # int32 environment steps
    demo_batch: jax.Array          # int32 M1
    background_batch: jax.Array    # int32 M2
    weight_decay: jax.Array        # decoupled (AdamW) shrink per update, times the learning rate
    demo_level: jax.Array          # target of the demonstrations' mean per-step reward (the anchor)
    demo_level_weight: jax.Array   # the anchor's weight; 0: off (SPEC 5)

    @classmethod
    def from_config(cls, gcl_config) -> "HParams":
        f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        i = lambda x: jnp.asarray(x, jnp.int32)  # noqa: E731
        return cls(learning_rate=f(gcl_config.learning_rate), weight_temperature=f(gcl_config.weight_temperature),
                   reward_every=i(gcl_config.reward_every), demo_batch=i(gcl_config.demo_batch),
                   background_batch=i(gcl_config.background_batch), weight_decay=f(gcl_config.weight_decay),
                   demo_level=f(gcl_config.demo_level),
                   demo_level_weight=f(gcl_config.demo_level_weight))


@struct.dataclass
class DemoData:
    """Demonstrations as given (raw observations; rescaled on the fly with the run's scaler),
    then the `negatives` episodes of counter-examples, if any."""
    obs: jax.Array      # [K, T, N, D]
    action: jax.Array   # [K, T, N, A]
    length: jax.Array   # [K] int32: valid steps of each episode
    negatives: int = struct.field(pytree_node=False, default=0)

    @property
    def num_trajectories(self) -> int:
        """Every fixed trajectory (the cache's first columns), negatives included."""
        return self.obs.shape[0] * self.obs.shape[2]

    @property
    def num_demo_trajectories(self) -> int:
        return (self.obs.shape[0] - self.negatives) * self.obs.shape[2]

    def split(self) -> tuple["DemoData", "DemoData | None"]:
        """(the demonstrations, the negatives or None)."""
        k = self.obs.shape[0] - self.negatives
        part = lambda sl: DemoData(obs=self.obs[sl], action=self.action[sl], length=self.length[sl])  # noqa: E731
        return part(slice(0, k)), (part(slice(k, None)) if self.negatives else None)


@struct.dataclass
class LearnedReward:
    """A learned reward as a function of raw observations: the observation scaling of the run that
    learned it travels with it (reward transfer, analysis)."""
    params: Any
    mean: jax.Array
    std: jax.Array
    network: Any = struct.field(pytree_node=False)   # networks.Reward
    state_action: bool = struct.field(pytree_node=False)

    def __call__(self, raw_obs: jax.Array, action: jax.Array) -> jax.Array:
        """r(s, a) of observations [..., D] (and actions [..., A]) -> [...]."""
        x = (raw_obs - self.mean) / self.std
        if self.state_action:
            x = jnp.concatenate([x, action], axis=-1)
        return self.network.apply(self.params, x)

    def absorbing_reward(self, raw_obs: jax.Array, action: jax.Array) -> jax.Array | None:
        """r of the absorbing state after a termination (`gcl.absorbing`; a scalar), else None.
        One observation [D] and action [A] only give the input's shape."""
        if not self.network.absorbing:
            return None
        x = jnp.concatenate([raw_obs, action], axis=-1) if self.state_action else raw_obs
        return self.network.apply(self.params, jnp.zeros(x.shape, jnp.float32), absorbing_state=True)

    def returns(self, obs: jax.Array, action: jax.Array, length: jax.Array | None = None) -> jax.Array:
        """R(tau) of every agent-trajectory of episodes [K, T, N, ...] -> [K, N] (all valid steps)."""
        return self.discounted_returns(obs, action, 1.0, length)

    def discounted_returns(self, obs: jax.Array, action: jax.Array, gamma, length: jax.Array | None = None
                           ) -> jax.Array:
        """sum_{t < length} gamma^t r(s_t, a_t) of episodes [K, T, N, ...] -> [K, N]: the value at t = 0
        that the policy's discounted objective sees, where `returns` counts every step alike (a
        long episode of small rewards against a short one of larger rewards)."""
        rewards = self(obs, action)                                    # [K, T, N]
        discount = jnp.asarray(gamma, rewards.dtype) ** jnp.arange(rewards.shape[1], dtype=rewards.dtype)
        discounted = rewards * discount[None, :, None]
        if length is None:
            return jnp.sum(discounted, axis=1)
        returns = jax.vmap(trajectory_sum)(discounted, length)
        absorbing = self.absorbing_reward(obs[0, 0, 0], action[0, 0, 0])
        if absorbing is None:
            return returns
        # A terminated episode goes on to T in the absorbing state, as in the objective.
        after = jnp.arange(rewards.shape[1])[None, :] >= length[:, None]                # [K, T]
        return returns + absorbing * jnp.sum(jnp.where(after, discount[None], 0.0), axis=1)[:, None]


@struct.dataclass
class Controller:
    weights: jax.Array  # [D + 1, A]
    std: jax.Array      # [A]

    def mean(self, obs: jax.Array) -> jax.Array:
        return obs @ self.weights[1:] + self.weights[0]


@struct.dataclass
class BackgroundSet:
    obs: jax.Array         # [S, T, N, D] rescaled
    action: jax.Array      # [S, T, N, A]
    length: jax.Array      # [S] int32 (0: empty slot)
    snapshots: Any         # policy params with a leading [S] axis
    cursor: jax.Array      # int32: next slot to overwrite
    filled: jax.Array      # int32: occupied slots
    last_insert_step: jax.Array  # int32: iteration of the last insert (no episode goes in twice)

    @property
    def slots(self) -> int:
        return self.length.shape[0]


@struct.dataclass
class GCLState:
    params: Any
    opt_state: Any
    controller: Controller
    background: BackgroundSet
    log_q: jax.Array       # [C + S, K*N + S*N]
    num_updates: jax.Array
    negative_controller: Controller | None = None   # fitted on the negatives, if any (C = 2)

    @property
    def controllers(self) -> tuple[Controller, ...]:
        """The fixed distributions, in cache-row order."""
        return (self.controller,) if self.negative_controller is None else (self.controller, self.negative_controller)


@struct.dataclass
class Batch:
    """The M1 + M3 + M2 trajectories of one reward update: demonstrations, negatives (M3 = 0
    without), background."""
    obs: jax.Array      # [M, T, D]
    action: jax.Array   # [M, T, A]
    mask: jax.Array     # [M, T] bool: step within the trajectory's length
    columns: jax.Array  # [M] int32: the trajectories' columns of the cache
    slots: jax.Array    # [M2] int32: the background trajectories' slots
    valid: jax.Array | None = None  # [M] bool: in the minibatch (traced sizes below the static ones)


# ----------------------------------------------------------------------------- controller


def fit_controller(obs: jax.Array, action: jax.Array, mask: jax.Array, ridge: float = 1e-6,
                   transform: Callable[[jax.Array], jax.Array] | None = None) -> Controller:
    """Per action dimension, least squares of a on [1, transform(s)] over the masked rows (obs
    [M, D], action [M, A], mask [M]; or [C, M, ...] in C chunks); sigma is the residual std. A
    tiny ridge keeps constant features (which rescaling maps to 0) from making the normal
    equations singular.

    Two passes over the chunks (normal equations, then residuals): only one chunk is ever
    transformed and widened, so the demonstrations (1.25 M rows of the swarm) are fitted with
    chunk-sized temporaries instead of three copies of the whole set."""
    if obs.ndim == 2:
        obs, action, mask = obs[None], action[None], mask[None]
    transform = transform or (lambda x: x)

    def rows(i):
        w = mask[i].astype(jnp.float32)[:, None]
        s = transform(obs[i])
        return jnp.concatenate([jnp.ones_like(s[:, :1]), s], axis=1) * w, action[i] * w, w

    def normal(i, totals):
        x, a, w = rows(i)
        return totals[0] + x.T @ x, totals[1] + x.T @ a, totals[2] + jnp.sum(w)

    dim = obs.shape[-1] + 1
    zeros = (jnp.zeros((dim, dim)), jnp.zeros((dim, action.shape[-1])), jnp.float32(0.0))
    xtx, xta, count = jax.lax.fori_loop(0, obs.shape[0], normal, zeros)
    scale = jnp.trace(xtx) / dim
    weights = jnp.linalg.solve(xtx + ridge * scale * jnp.eye(dim), xta)

    def squares(i, total):
        x, a, _ = rows(i)
        return total + jnp.sum((a - x @ weights) ** 2, axis=0)  # masked rows: 0 - 0

    std = jnp.sqrt(jax.lax.fori_loop(0, obs.shape[0], squares, jnp.zeros(action.shape[-1])) / jnp.maximum(count, 1.0))
    return Controller(weights=weights, std=jnp.maximum(std, 1e-6))


# ----------------------------------------------------------------------------- trajectory densities

# `log_prob_fn(params, obs [..., D], action [..., A]) -> [...]` is the per-step log-density of a
# policy snapshot; the controller has its own (`controller_log_prob`).


def controller_log_prob(controller: Controller, kind: str, low: float, high: float):
    def fn(obs, action):
        mean = controller.mean(obs)
        return distributions.log_prob(kind, action, mean, jnp.broadcast_to(controller.std, mean.shape), low, high)
    return fn


def trajectory_sum(per_step: jax.Array, length: jax.Array) -> jax.Array:
    """Sum over the first `length` steps of axis 0 ([T, ...] -> [...]): all T steps count."""
    mask = jnp.arange(per_step.shape[0]) < length
    return jnp.sum(jnp.where(mask.reshape((-1,) + (1,) * (per_step.ndim - 1)), per_step, 0.0), axis=0)


def episode_log_q(step_log_prob: Callable, obs: jax.Array, action: jax.Array, length: jax.Array) -> jax.Array:
    """log q(tau) of the N agent-trajectories of one episode (obs [T, N, D]) -> [N]."""
    return trajectory_sum(step_log_prob(obs, action), length)


# Episodes per trip of the cache loops below. Why: on a GPU one episode (T N rows through the
# policy) is a few microseconds of work behind a fixed launch cost, so a trip per episode made the
# 24-neighbour cache update 90 trips and 19 ms (RESULTS session 61); 4 episodes of 25 fish are
# 100k rows, the size of a replay refresh chunk, so the reward update's peak memory stays as it was.
EPISODE_CHUNK = 4


def over_episode_chunks(count: int, chunk: int, body: Callable, init):
    """`replay.over_row_chunks` over `count` episodes, `chunk` a trip, for `body(start, c, carry)`:
    the shifted last chunk rewrites entries an earlier chunk wrote, with the same values."""
    return replay.over_row_chunks(count, chunk, lambda start, c, index, fresh, carry: body(start, c, carry), init,
                                  min_chunks=1)


def episodes_log_q(step_log_prob: Callable, obs: jax.Array, action: jax.Array, length: jax.Array) -> jax.Array:
    """`episode_log_q` of c episodes at once (obs [c, T, N, D]) -> [c, N]."""
    return jax.vmap(lambda o, a, l: episode_log_q(step_log_prob, o, a, l))(obs, action, length)


def _slice(x, start, c):
    return jax.lax.dynamic_slice_in_dim(x, start, c)


def demo_columns(step_log_prob: Callable, demos: DemoData, rescale: Callable, chunk: int = EPISODE_CHUNK
                 ) -> jax.Array:
    """log q of every demonstration trajectory -> [K*N] (episode-major), `chunk` episodes a trip."""
    k, n = demos.obs.shape[0], demos.obs.shape[2]

    def body(start, c, out):
        q = episodes_log_q(step_log_prob, rescale(_slice(demos.obs, start, c)), _slice(demos.action, start, c),
                           _slice(demos.length, start, c))
        return jax.lax.dynamic_update_slice_in_dim(out, q, start, 0)
    return over_episode_chunks(k, chunk, body, jnp.zeros((k, n), jnp.float32)).reshape(-1)


def background_row(step_log_prob: Callable, bg: BackgroundSet, chunk: int = EPISODE_CHUNK) -> jax.Array:
    """log q of every background slot's trajectories -> [S, N], slots read in place by dynamic
    slices: `lax.map` over the slot axis made vmapped seeds transpose the whole background set to
    slots-first and back (960 MB each way at 24 neighbours, 4 seeds)."""
    def body(start, c, rows):
        q = episodes_log_q(step_log_prob, _slice(bg.obs, start, c), _slice(bg.action, start, c),
                           _slice(bg.length, start, c))
        return jax.lax.dynamic_update_slice_in_dim(rows, q, start, 0)
    return over_episode_chunks(bg.slots, chunk, body, jnp.zeros((bg.slots, bg.obs.shape[2]), jnp.float32))


# ----------------------------------------------------------------------------- background set and cache


def init_background(slots: int, steps: int, agents: int, obs_dim: int, act_dim: int, params) -> BackgroundSet:
    return BackgroundSet(
        obs=jnp.zeros((slots, steps, agents, obs_dim), jnp.float32),
        action=jnp.zeros((slots, steps, agents, act_dim), jnp.float32),
        length=jnp.zeros((slots,), jnp.int32),
        snapshots=jax.tree_util.tree_map(lambda p: jnp.zeros((slots,) + p.shape, p.dtype), params),
        cursor=jnp.int32(0), filled=jnp.int32(0), last_insert_step=jnp.int32(-1))


def insert(state: GCLState, obs: jax.Array, action: jax.Array, length: jax.Array, snapshot, step: jax.Array,
           log_prob_fn: Callable, controller_fns: Sequence[Callable], demos: DemoData, rescale: Callable,
           valid: jax.Array | bool = True, chunk: int = EPISODE_CHUNK) -> GCLState:
    """Put one episode (obs [T, N, D] rescaled) and its policy snapshot into the oldest slot, then
    recompute that slot's cache row (the snapshot on every trajectory) and its N columns (every
    distribution on the new trajectories). `controller_fns`: the per-step log-densities of the
    fixed distributions (`state.controllers`). With `valid` false nothing changes; the choice is made
    per slot, row and column, not by selecting between two whole states (a copy of the set)."""
    bg = state.background
    slot = bg.cursor
    row_index = len(controller_fns) + slot
    n = obs.shape[1]
    valid = jnp.asarray(valid)
    put = lambda array, value: array.at[slot].set(jnp.where(valid, value, array[slot]))  # noqa: E731
    bg = bg.replace(obs=put(bg.obs, obs), action=put(bg.action, action), length=put(bg.length, length),
                    snapshots=jax.tree_util.tree_map(put, bg.snapshots, snapshot),
                    cursor=jnp.where(valid, (slot + 1) % bg.slots, slot),
                    filled=jnp.where(valid, jnp.minimum(bg.filled + 1, bg.slots), bg.filled),
                    last_insert_step=jnp.where(valid, jnp.asarray(step, jnp.int32), bg.last_insert_step))
    snapshot_fn = lambda o, a: log_prob_fn(snapshot, o, a)  # noqa: E731
    # Row: the new snapshot on the demonstrations and on every background slot (empty ones too:
    # their columns are never sampled).
    row_demo = demo_columns(snapshot_fn, demos, rescale, chunk)
    row = jnp.concatenate([row_demo, background_row(snapshot_fn, bg, chunk).reshape(-1)])
    # Columns: the controllers and every snapshot (the new one included) on the new trajectories,
    # `chunk` snapshots a trip (vmapped over their parameters).
    column_controllers = jnp.stack([episode_log_q(fn, obs, action, length) for fn in controller_fns])

    def snapshot_columns(start, c, out):
        params = jax.tree_util.tree_map(lambda p: _slice(p, start, c), bg.snapshots)
        q = jax.vmap(lambda p: episode_log_q(lambda o, a: log_prob_fn(p, o, a), obs, action, length))(params)
        return jax.lax.dynamic_update_slice_in_dim(out, q, start, 0)
    column_snapshots = over_episode_chunks(bg.slots, chunk, snapshot_columns, jnp.zeros((bg.slots, n), jnp.float32))
    columns = jnp.concatenate([column_controllers, column_snapshots], axis=0)   # [C + S, N]
    log_q = state.log_q.at[row_index].set(jnp.where(valid, row, state.log_q[row_index]))
    start = demos.num_trajectories + slot * n
    old_columns = jax.lax.dynamic_slice(log_q, (0, start), columns.shape)
    log_q = jax.lax.dynamic_update_slice(log_q, jnp.where(valid, columns, old_columns), (0, start))
    return state.replace(background=bg, log_q=log_q)


def insert_many(state: GCLState, obs: jax.Array, action: jax.Array, length: jax.Array, snapshot, step: jax.Array,
                log_prob_fn: Callable, controller_fns: Sequence[Callable], demos: DemoData, rescale: Callable,
                valid: jax.Array, chunk: int = EPISODE_CHUNK) -> GCLState:
    """Insert the valid ones of M <= S episodes (obs [M, T, N, D] rescaled, oldest first), all with
    the same policy `snapshot`: the cache of M `insert` calls in a row, at a fraction of the cost.

    Why: every new slot's row is the one snapshot on every trajectory, so it is computed once, not
    M times, and the new trajectories' columns in the new rows are entries of that row; only the
    surviving older snapshots are evaluated on the new trajectories. Seeding 512 slots of Walker2d
    (612 trajectories of 1,000 steps) took about 580 M policy log-densities one insert at a time,
    half an hour on a CPU core; here 0.6 M. Rows of unoccupied slots are left as they are (their
    pool weight is zero, and a later insert rewrites the whole row)."""
    bg = state.background
    s, m, n = bg.slots, obs.shape[0], obs.shape[2]
    if m > s:
        raise ValueError(f"insert_many: {m} episodes for a background set of {s} slots")
    fixed = len(controller_fns)
    valid = jnp.asarray(valid, bool)
    count = jnp.sum(valid.astype(jnp.int32))
    slot = (bg.cursor + jnp.cumsum(valid.astype(jnp.int32)) - 1) % s
    target = jnp.where(valid, slot, s)   # out of range: dropped
    put = lambda array, value: array.at[target].set(value, mode="drop")  # noqa: E731
    survivors = jnp.minimum(bg.filled, s - count)   # older occupied slots that keep their episode
    bg = bg.replace(obs=put(bg.obs, obs), action=put(bg.action, action), length=put(bg.length, length),
                    snapshots=jax.tree_util.tree_map(lambda a, p: put(a, jnp.broadcast_to(p, (m,) + p.shape)),
                                                     bg.snapshots, snapshot),
                    cursor=(bg.cursor + count) % s, filled=jnp.minimum(bg.filled + count, s),
                    last_insert_step=jnp.where(count > 0, jnp.asarray(step, jnp.int32), bg.last_insert_step))
    snapshot_fn = lambda o, a: log_prob_fn(snapshot, o, a)  # noqa: E731
    # The new rows: the snapshot on the demonstrations and on every slot's (new) contents.
    row = jnp.concatenate([demo_columns(snapshot_fn, demos, rescale, chunk),
                           background_row(snapshot_fn, bg, chunk).reshape(-1)])
    log_q = state.log_q.at[jnp.where(valid, fixed + slot, fixed + s)].set(
        jnp.broadcast_to(row, (m,) + row.shape), mode="drop")
    # The new columns: the controllers' rows, then every surviving older snapshot's row, on the
    # new trajectories (episode i's N columns start at num_trajectories + slot_i N).
    columns = demos.num_trajectories + slot[:, None] * n + jnp.arange(n)[None, :]            # [M, N]
    columns = jnp.where(valid[:, None], columns, log_q.shape[1])
    on_new = lambda fn: jax.vmap(lambda o, a, l: episode_log_q(fn, o, a, l))(obs, action, length)  # noqa: E731
    for c, fn in enumerate(controller_fns):
        log_q = log_q.at[c, columns].set(on_new(fn), mode="drop")

    def survivor(i, log_q):
        old = (bg.cursor - count - survivors + i) % s   # the newest `survivors` slots before this insert
        params = jax.tree_util.tree_map(lambda p: p[old], bg.snapshots)
        return log_q.at[fixed + old, columns].set(on_new(lambda o, a: log_prob_fn(params, o, a)), mode="drop")
    log_q = jax.lax.fori_loop(0, survivors, survivor, log_q)
    return state.replace(background=bg, log_q=log_q)


def full_log_q(log_prob_fn: Callable, controller_fns: Sequence[Callable], background: BackgroundSet,
               demos: DemoData, rescale: Callable) -> jax.Array:
    """The whole cache from scratch: O(pool^2), for tests and for checking the incremental one."""
    def row(step_fn):   # one episode at a time, independent of the chunked loops it checks
        demo = jax.lax.map(lambda ep: episode_log_q(step_fn, rescale(ep[0]), ep[1], ep[2]),
                           (demos.obs, demos.action, demos.length))
        bg = jax.lax.map(lambda ep: episode_log_q(step_fn, *ep), (background.obs, background.action,
                                                                  background.length))
        return jnp.concatenate([demo.reshape(-1), bg.reshape(-1)])
    rows = [row(fn) for fn in controller_fns]
    rows += [row(lambda o, a, s=s: log_prob_fn(jax.tree_util.tree_map(lambda p: p[s], background.snapshots), o, a))
             for s in range(background.slots)]
    return jnp.stack(rows)


# ----------------------------------------------------------------------------- importance weights


def pool_log_alpha(filled: jax.Array, slots: int, demo_batch, background_batch, negative_batch: int = 0
                   ) -> jax.Array:
    """log alpha_k over the whole pool [C + S], M = M1 + M3 + M2: the controller draws M1/M of a
    minibatch, the negatives' controller (only with M3 > 0) M3/M, each of the `filled` snapshots
    (N trajectories each, sampled uniformly) (M2/M) / filled."""
    m1, m2 = jnp.asarray(demo_batch, jnp.float32), jnp.asarray(background_batch, jnp.float32)
    m = m1 + m2 + negative_batch
    occupied = jnp.arange(slots) < filled
    snapshot = jnp.log(m2 / m) - jnp.log(jnp.maximum(filled, 1).astype(jnp.float32))
    fixed = [jnp.log(m1 / m)] + ([jnp.log(negative_batch / m)] if negative_batch else [])
    return jnp.concatenate([jnp.stack(fixed), jnp.where(occupied, snapshot, -jnp.inf)])


def pooled_log_weights(log_alpha: jax.Array, log_q: jax.Array) -> jax.Array:
    """log w_j = -logsumexp_k(log alpha_k + log q_k(tau_j)) of columns [K, J] (already tempered)."""
    return -jax.nn.logsumexp(log_alpha[:, None] + log_q, axis=0)


def log_weights(log_q: jax.Array, batch: Batch, filled: jax.Array, demo_batch, background_batch,
                pooling: str, temperature=1.0, negative_batch: int = 0) -> jax.Array:
    """log w_j = -logsumexp_k(log alpha_k + log q_k(tau_j) / temperature) for the M sampled
    trajectories; temperature 1 is the exact estimator of SPEC 5. With `negative_batch` M3 > 0
    row 1 of the cache is the negatives' controller.

    pooling "full": every distribution in the pool (SPEC 5). "minibatch": as the reference code,
    only the controllers (alpha M1/M and M3/M) and the policies of the sampled background
    trajectories (1/M each, duplicates counted)."""
    sampled = log_q[:, batch.columns] / temperature                     # [C + S, M]
    fixed = 2 if negative_batch else 1
    if pooling == "full":
        log_alpha = pool_log_alpha(filled, log_q.shape[0] - fixed, demo_batch, background_batch, negative_batch)
        return pooled_log_weights(log_alpha, sampled)
    if pooling == "minibatch":
        m1, m2 = jnp.asarray(demo_batch, jnp.float32), jnp.asarray(background_batch, jnp.float32)
        m = m1 + m2 + negative_batch
        rows = jnp.concatenate([jnp.arange(fixed, dtype=jnp.int32), fixed + batch.slots])
        in_batch = jnp.arange(batch.slots.shape[0]) < background_batch   # masked draws pool nothing
        fixed_alpha = [jnp.log(m1 / m)] + ([jnp.log(negative_batch / m)] if negative_batch else [])
        log_alpha = jnp.concatenate([jnp.stack(fixed_alpha), jnp.where(in_batch, -jnp.log(m), -jnp.inf)])
        return -jax.nn.logsumexp(log_alpha[:, None] + sampled[rows], axis=0)
    raise ValueError(f"unknown pooling {pooling!r}")


def effective_sample_size(log_w: jax.Array) -> jax.Array:
    """(sum w)^2 / sum w^2, in log space."""
    return jnp.exp(2.0 * jax.nn.logsumexp(log_w) - jax.nn.logsumexp(2.0 * log_w))


def background_share(log_w: jax.Array, returns: jax.Array, is_background: jax.Array) -> jax.Array:
    """Share of the estimate sum_j w_j exp(R_j) of Z that the background trajectories carry
    (`log_w` masked to -inf outside the minibatch). It is the whole weight with which the
    objective pushes the reward of the policy's own behaviour down: near 0 the demonstrations
    alone make up Z, and the reward stops separating them from the background. With weights
    tempered by T that happens once R(demo) - R(background) exceeds about the gap of their log w,
    (delta log q) / T: a cap on the reward's contrast (docs/RESULTS.md, session 31)."""
    terms = log_w + returns
    return jnp.exp(jax.nn.logsumexp(jnp.where(is_background, terms, -jnp.inf)) - jax.nn.logsumexp(terms))


# ----------------------------------------------------------------------------- the objective and the update


def sample_batch(key: jax.Array, demos: DemoData, background: BackgroundSet, demo_batch: int,
                 background_batch: int, rescale: Callable, demo_count=None, background_count=None,
                 negative_batch: int = 0) -> Batch:
    """Draw the static maxima `demo_batch` + `background_batch` (and `negative_batch` negatives,
    all in the minibatch); `*_count` (traced, default the maxima) say how many of the first two
    are in the minibatch."""
    k_demo, k_slot, k_agent = jax.random.split(key, 3)
    n = demos.obs.shape[2]
    demo_cols = _draws(k_demo, demo_batch, demos.num_demo_trajectories)
    if negative_batch:
        # A key of its own, so that the other draws are those of a run without negatives.
        negative_cols = demos.num_demo_trajectories + _draws(jax.random.fold_in(key, 3), negative_batch,
                                                             demos.num_trajectories - demos.num_demo_trajectories)
        demo_cols = jnp.concatenate([demo_cols, negative_cols])
    episode, agent = demo_cols // n, demo_cols % n
    slots = _draws(k_slot, background_batch, jnp.maximum(background.filled, 1))
    bg_agent = _draws(k_agent, background_batch, n)
    t = background.obs.shape[1]
    steps = jnp.arange(t)
    obs = jnp.concatenate([rescale(demos.obs[episode, :, agent]), background.obs[slots, :, bg_agent]])
    action = jnp.concatenate([demos.action[episode, :, agent], background.action[slots, :, bg_agent]])
    length = jnp.concatenate([demos.length[episode], background.length[slots]])
    columns = jnp.concatenate([demo_cols, demos.num_trajectories + slots * n + bg_agent])
    demo_count = demo_batch if demo_count is None else demo_count
    background_count = background_batch if background_count is None else background_count
    valid = jnp.concatenate([jnp.arange(demo_batch) < demo_count, jnp.ones((negative_batch,), bool),
                             jnp.arange(background_batch) < background_count])
    return Batch(obs=obs, action=action, mask=steps[None, :] < length[:, None], columns=columns, slots=slots,
                 valid=valid)


def _draws(key: jax.Array, count: int, high) -> jax.Array:
    """`count` uniform integers in [0, high), draw i from its own folded key: the first m draws
    do not depend on `count`, so a traced minibatch size below the static one samples exactly
    what a program compiled for that size samples."""
    return jax.vmap(lambda i: jax.random.randint(jax.random.fold_in(key, i), (), 0, high))(jnp.arange(count))


def trajectory_returns(reward_fn: Callable, params, batch: Batch, absorbing_fn: Callable | None = None
                       ) -> jax.Array:
    """R(tau) = sum over every valid step of r(s_t, a_t) -> [M]; with `absorbing_fn` (params ->
    the absorbing state's reward, `gcl.absorbing`) plus that reward for each of the T - length
    steps after a termination."""
    return _returns_and_rewards(reward_fn, params, batch, absorbing_fn)[0]


def _returns_and_rewards(reward_fn: Callable, params, batch: Batch, absorbing_fn: Callable | None = None
                         ) -> tuple[jax.Array, jax.Array]:
    rewards = jnp.where(batch.mask, reward_fn(params, batch.obs, batch.action), 0.0)   # [M, T]
    returns = jnp.sum(rewards, axis=1)
    if absorbing_fn is not None:
        # Every episode that ends before T ended by a termination (truncation comes at T only).
        returns = returns + absorbing_fn(params) * jnp.sum(~batch.mask, axis=1)
    return returns, rewards


def demo_level(rewards: jax.Array, mask: jax.Array, demo_batch: int, valid: jax.Array | None = None) -> jax.Array:
    """Mean per-step reward over the valid steps of the minibatch's demonstrations (rewards and
    mask [M, T], the first `demo_batch` rows demonstrations)."""
    steps = mask[:demo_batch] if valid is None else mask[:demo_batch] & valid[:demo_batch, None]
    return jnp.sum(jnp.where(steps, rewards[:demo_batch], 0.0)) / jnp.maximum(jnp.sum(steps), 1)


def level_penalty(level: jax.Array, target, weight, steps: int) -> jax.Array:
    """The anchor (not in SPEC 5): weight x T x (level - target)^2. L cannot see a constant added
    to r at every step once every trajectory has all T steps (it cancels between the
    demonstrations' mean and log Z), so nothing holds the level of the reward where the
    demonstrations go; on Walker2d it drifted from 0.2 to 0.017 per step and staying up stopped
    paying (RESULTS, session 40). The factor T puts its gradient on L's scale (R sums T steps)."""
    return weight * steps * (level - target) ** 2


def objective(returns: jax.Array, log_w: jax.Array, demo_batch: int, valid: jax.Array | None = None
              ) -> tuple[jax.Array, jax.Array]:
    """(L, log Z estimate): L = mean_demo R - log Z, log Z = logsumexp_j(log w_j + R_j) - log M,
    over the `valid` trajectories (all by default; the first `demo_batch` are demonstrations)."""
    if valid is None:
        valid = jnp.ones(returns.shape, bool)
    count = jnp.sum(valid).astype(jnp.float32)
    log_z = jax.nn.logsumexp(jnp.where(valid, log_w + returns, -jnp.inf)) - jnp.log(count)
    demo_valid = valid[:demo_batch]
    demo_mean = jnp.sum(jnp.where(demo_valid, returns[:demo_batch], 0.0)) / jnp.sum(demo_valid)
    return demo_mean - log_z, log_z


def _masked_mean(x, valid):
    return jnp.sum(jnp.where(valid, x, 0.0)) / jnp.maximum(jnp.sum(valid), 1)


def update(state: GCLState, key: jax.Array, hp: HParams, reward_fn: Callable, optimizer: optax.GradientTransformation,
           demos: DemoData, rescale: Callable, demo_batch: int, background_batch: int, pooling: str,
           negative_batch: int = 0, absorbing_fn: Callable | None = None):
    """One Adam ascent step on L; returns (state, stats). `negative_batch` M3 needs negatives in
    `demos` and the negatives' controller in `state`; `absorbing_fn` see `trajectory_returns`."""
    batch = sample_batch(key, demos, state.background, demo_batch, background_batch, rescale,
                         hp.demo_batch, hp.background_batch, negative_batch)
    log_w = log_weights(state.log_q, batch, state.background.filled, hp.demo_batch, hp.background_batch, pooling,
                        hp.weight_temperature, negative_batch)

    def loss_fn(params):
        returns, rewards = _returns_and_rewards(reward_fn, params, batch, absorbing_fn)
        value, log_z = objective(returns, log_w, demo_batch, batch.valid)
        level = demo_level(rewards, batch.mask, demo_batch, batch.valid)
        penalty = level_penalty(level, hp.demo_level, hp.demo_level_weight, batch.mask.shape[1])
        return penalty - value, (returns, log_z, value, level)

    (_, (returns, log_z, value, level)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    direction, opt_state = optimizer.update(grads, state.opt_state, state.params)
    # Decoupled weight decay: off by default (SPEC 5 has none), an option against the learned
    # reward's oscillation seen in the MuJoCo runs; with 0 the step is exactly Adam's.
    params = jax.tree_util.tree_map(lambda p, d: p - hp.learning_rate * (d + hp.weight_decay * p),
                                    state.params, direction)
    masked = jnp.where(batch.valid, log_w, -jnp.inf)
    stats = {"objective": value, "log_z": log_z, "demo_level": level, "ess": effective_sample_size(masked),
             "ess_z": effective_sample_size(masked + returns),
             "background_share": background_share(masked, returns,
                                                  jnp.arange(returns.shape[0]) >= demo_batch + negative_batch),
             "demo_return": _masked_mean(returns[:demo_batch], batch.valid[:demo_batch]),
             "background_return": _masked_mean(returns[demo_batch + negative_batch:],
                                               batch.valid[demo_batch + negative_batch:])}
    if negative_batch:
        stats["negative_return"] = jnp.mean(returns[demo_batch:demo_batch + negative_batch])
    if absorbing_fn is not None:
        stats["absorbing_reward"] = absorbing_fn(state.params)  # r_abs, beside demo_level: a fall's price
    return state.replace(params=params, opt_state=opt_state, num_updates=state.num_updates + 1), stats


def make_optimizer(config) -> optax.GradientTransformation:
    """Adam's direction; the traced learning rate is applied by `update`."""
    return optax.scale_by_adam(b1=config.adam_b1, b2=config.adam_b2, eps=config.adam_eps)
