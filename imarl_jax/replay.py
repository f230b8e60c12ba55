"""Replay memory of time steps with all agents, and its V-tbc (Retrace) targets (SPEC 3 and 4).

Layout `[rows, E, N, ...]` with rows = capacity // E: row r holds one time step of every
environment, so an environment's steps are contiguous along axis 0 and "the next step" of an
entry is the next row (modulo the ring). Insertion writes one row at `cursor`; nothing is rolled.

The fields live in three packed arrays, grouped by when they are written: `steps` (obs, action,
behaviour policy: written at insertion, rescaled once), `visits` (V, V-tbc, rho, far flag, reward
and the policy at the last visit: rewritten by every update that samples the entry, the rewards by
every reward update) and `ends` (per time step and environment: terminated, truncated, final
slot, episode step). Why: on a GPU an update is a chain of tiny kernels, about one per array it
gathers from or scatters to, so one array per field cost a kernel per field (docs/RESULTS.md,
session 50). The reward sits in `visits`, not `steps`: a loop that rewrote a column of `steps`
made XLA copy all the stored observations around it. Fields are read by name (`mem.obs`,
`mem.rho`, ...: views) and written whole with `with_fields` (O(capacity): tests and amortised callers).

Per-update work (sampling, write-back, the far-policy count) is O(minibatch). The O(capacity)
operations, the V-tbc refresh by a reverse associative scan and the one-off state rescaling, are
called at amortised intervals by the training loop.

Truncated episodes need V(s_final) of their real final state: those states live in a small ring
per environment (`final_obs`, at most rows // T + 2 truncated episodes fit in replay), linked from
the truncated row by `final_slot`.
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
from flax import struct

# Columns of `visits` (then pi_mean [A] and pi_std [A]) and of `ends`.
VALUE, VTBC, RHO, FAR, REWARD, PI = 0, 1, 2, 3, 4, 5
TERMINATED, TRUNCATED, FINAL_SLOT, EPISODE_STEP = 0, 1, 2, 3


@struct.dataclass
class ReplayMemory:
    steps: jax.Array        # [R, E, N, D + 3A]: obs (rescaled once the scaler is fitted) | action | mu_mean | mu_std
    visits: jax.Array       # [R, E, N, 5 + 2A]: V(s_t) | V-tbc | rho | far (0/1) | reward | pi_mean | pi_std
    ends: jax.Array         # [R, E, 4] int32: terminated | truncated | final_slot | episode_step
    next_episode_step: jax.Array  # [E] int32: the index the next inserted step gets
    final_obs: jax.Array    # [F, E, N, D]
    final_value: jax.Array  # [F, E, N]
    final_cursor: jax.Array  # [E] int32
    cursor: jax.Array       # int32: next row to write
    size: jax.Array         # int32: filled rows
    far_count: jax.Array    # int32: far-policy (t, agent) samples in replay
    obs_dim: int = struct.field(pytree_node=False, default=0)

    @property
    def rows(self) -> int:
        return self.steps.shape[0]

    @property
    def num_envs(self) -> int:
        return self.steps.shape[1]

    @property
    def num_agents(self) -> int:
        return self.steps.shape[2]

    @property
    def act_dim(self) -> int:
        return (self.steps.shape[-1] - self.obs_dim) // 3

    def _columns(self) -> dict[str, tuple[str, int, int]]:
        """name -> (packed array, first column, width); width 0: one column without its axis."""
        d, a = self.obs_dim, self.act_dim
        return {"obs": ("steps", 0, d), "action": ("steps", d, a), "mu_mean": ("steps", d + a, a),
                "mu_std": ("steps", d + 2 * a, a), "reward": ("visits", REWARD, 0),
                "value": ("visits", VALUE, 0), "vtbc": ("visits", VTBC, 0), "rho": ("visits", RHO, 0),
                "far": ("visits", FAR, 0), "pi_mean": ("visits", PI, a), "pi_std": ("visits", PI + a, a),
                "terminated": ("ends", TERMINATED, 0), "truncated": ("ends", TRUNCATED, 0),
                "final_slot": ("ends", FINAL_SLOT, 0), "episode_step": ("ends", EPISODE_STEP, 0)}

    def field(self, name: str) -> jax.Array:
        """One stored field as its own array (a slice of a packed one)."""
        array, start, width = self._columns()[name]
        packed = getattr(self, array)
        value = packed[..., start] if width == 0 else packed[..., start:start + width]
        if name in ("far", "terminated", "truncated"):
            return value > 0.5 if name == "far" else value.astype(bool)
        return value

    def with_fields(self, **fields) -> "ReplayMemory":
        """Overwrite whole fields by name (O(capacity)); other arguments go to `replace`."""
        columns = self._columns()
        packed, rest = {}, {}
        for name, value in fields.items():
            if name not in columns:
                rest[name] = value
                continue
            array, start, width = columns[name]
            target = packed.get(array, getattr(self, array))
            value = jnp.asarray(value).astype(target.dtype)
            value = value[..., None] if width == 0 else value
            packed[array] = jax.lax.dynamic_update_slice(target, value, (0,) * (target.ndim - 1) + (start,))
        return self.replace(**packed, **rest)

    obs = property(lambda self: self.field("obs"))
    action = property(lambda self: self.field("action"))
    mu_mean = property(lambda self: self.field("mu_mean"))
    mu_std = property(lambda self: self.field("mu_std"))
    reward = property(lambda self: self.field("reward"))
    value = property(lambda self: self.field("value"))
    vtbc = property(lambda self: self.field("vtbc"))
    rho = property(lambda self: self.field("rho"))
    far = property(lambda self: self.field("far"))
    pi_mean = property(lambda self: self.field("pi_mean"))
    pi_std = property(lambda self: self.field("pi_std"))
    terminated = property(lambda self: self.field("terminated"))
    truncated = property(lambda self: self.field("truncated"))
    final_slot = property(lambda self: self.field("final_slot"))
    episode_step = property(lambda self: self.field("episode_step"))

    def num_samples(self) -> jax.Array:
        """(t, agent) samples in replay."""
        return self.size * self.num_envs * self.num_agents

    def off_policy_fraction(self) -> jax.Array:
        return self.far_count / jnp.maximum(self.num_samples(), 1)


@struct.dataclass
class Batch:
    """B sampled time steps with all N agents; `rows`/`envs` locate them for the write-back."""
    rows: jax.Array       # [B]
    envs: jax.Array       # [B]
    obs: jax.Array        # [B, N, D]
    action: jax.Array     # [B, N, A]
    mu_mean: jax.Array
    mu_std: jax.Array
    reward: jax.Array     # [B, N]
    next_vtbc: jax.Array  # [B, N] V-tbc of s_{t+1} (0 if terminal, V(s_final) if truncated)
    bootstrap_own: jax.Array  # [B] bool: newest row of a running episode: use V(s_t) for s_{t+1}
    visits: jax.Array | None = None  # [B, N, 5 + 2A] the entries' `visits` as sampled (for the write-back)
    unique: jax.Array | None = None  # [B] bool: the last sample with its (row, env) (`draw`)


def init(capacity: int, num_envs: int, num_agents: int, obs_dim: int, act_dim: int,
         episode_length: int) -> ReplayMemory:
    rows = capacity // num_envs
    if rows < 2:
        raise ValueError("replay capacity must hold at least two time steps per environment")
    finals = rows // episode_length + 2
    f32 = jnp.float32
    shape = (rows, num_envs, num_agents)
    ones = jnp.ones(shape + (act_dim,), f32)
    steps = jnp.zeros(shape + (obs_dim + 3 * act_dim,), f32).at[..., obs_dim + 2 * act_dim:].set(1.0)  # mu_std 1
    visits = jnp.concatenate([jnp.zeros(shape + (2,), f32), jnp.ones(shape + (1,), f32),  # V, V-tbc; rho 1
                              jnp.zeros(shape + (2 + act_dim,), f32), ones], axis=-1)      # far, reward, pi_mean; pi_std 1
    return ReplayMemory(
        steps=steps, visits=visits, ends=jnp.zeros((rows, num_envs, 4), jnp.int32),
        next_episode_step=jnp.zeros((num_envs,), jnp.int32),
        final_obs=jnp.zeros((finals, num_envs, num_agents, obs_dim), f32),
        final_value=jnp.zeros((finals, num_envs, num_agents), f32),
        final_cursor=jnp.zeros((num_envs,), jnp.int32),
        cursor=jnp.int32(0), size=jnp.int32(0), far_count=jnp.int32(0), obs_dim=obs_dim)


def insert(mem: ReplayMemory, obs, action, mu_mean, mu_std, reward, value, terminated, truncated,
           final_obs, final_value, row=None) -> ReplayMemory:
    """Write one time step of every environment ([E, N, ...]; terminated/truncated [E]).

    `row` is where it goes, `mem.cursor` by default. A trainer whose seeds run in lockstep passes
    the row computed from its unbatched iteration index: under the seed vmap a batched cursor
    turns every write into a scatter, which XLA copies whole replay fields around (O(capacity)
    per iteration), while an unbatched row stays an in-place dynamic-update-slice."""
    row = mem.cursor if row is None else row
    env_index = jnp.arange(mem.num_envs)
    slot = mem.final_cursor
    keep = lambda new, old: jnp.where(truncated.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)  # noqa: E731
    final_obs_all = mem.final_obs.at[slot, env_index].set(keep(final_obs, mem.final_obs[slot, env_index]))
    final_value_all = mem.final_value.at[slot, env_index].set(keep(final_value, mem.final_value[slot, env_index]))
    finals = mem.final_obs.shape[0]
    put = lambda array, new: jax.lax.dynamic_update_index_in_dim(array, new.astype(array.dtype), row, 0)  # noqa: E731
    # The overwritten row's far samples leave the count; new entries are on-policy. XLA cannot
    # order a read of the row with no data path to its in-place write, and then copies the whole
    # field to keep the old one alive, every iteration (benchmarks/hlo_copies.py). A data path
    # from one reader is not enough: the GPU compiler of the IRL program duplicated the sum into
    # a second fusion that had none, and copied `visits` twice per iteration (about 1.9 GB at
    # 4 seeds of 24 neighbours, most of a 5x slowdown; RESULTS session 58). The barrier makes the
    # write take the field only after the count is computed. `cleared` (`removed < 0` is always
    # false) keeps the data path for compilers that ignore barriers.
    removed = jnp.sum(mem.visits[row, ..., FAR]).astype(jnp.int32)
    removed, visits_field = jax.lax.optimization_barrier((removed, mem.visits))
    cleared = jnp.broadcast_to(jnp.where(removed < 0, 1.0, 0.0), value.shape)
    column = lambda x: x[..., None].astype(jnp.float32)  # noqa: E731
    steps = jnp.concatenate([obs, action, mu_mean, mu_std], axis=-1)
    visits = jnp.concatenate([column(value), column(value), column(jnp.ones_like(value)), column(cleared),
                              column(reward), mu_mean, mu_std], axis=-1)
    ends = jnp.stack([terminated.astype(jnp.int32), truncated.astype(jnp.int32), slot, mem.next_episode_step], -1)
    return mem.replace(
        steps=put(mem.steps, steps), visits=put(visits_field, visits), ends=put(mem.ends, ends),
        next_episode_step=jnp.where(terminated | truncated, 0, mem.next_episode_step + 1),
        final_obs=final_obs_all, final_value=final_value_all,
        final_cursor=jnp.where(truncated, (slot + 1) % finals, slot),
        cursor=(row + 1) % mem.rows, size=jnp.minimum(mem.size + 1, mem.rows),
        far_count=mem.far_count - removed)


@struct.dataclass
class Draw:
    """Which entries minibatches take, each [B], or [U, B] for U minibatches drawn at once: rows,
    envs, `unique` (the last sample with its (row, env) in its minibatch), and what each entry's
    successor is where replay's episode ends say so (`at`)."""
    rows: jax.Array
    envs: jax.Array
    unique: jax.Array
    ended: jax.Array      # the entry's episode terminated or was truncated at it
    end_value: jax.Array  # [..., N] the V-tbc of s_{t+1} where it ended: 0 if terminal, V(s_final) if truncated
    own: jax.Array        # the newest row of a running episode (its successor is not stored yet)


def at(mem: ReplayMemory, rows: jax.Array, envs: jax.Array) -> Draw:
    """The `Draw` of entries (rows, envs), [B] or [U, B]. The episode ends, final values and cursor
    it reads change only at an insert or at amortised refreshes, never in an update, so training
    reads them once per iteration for all its updates (on a GPU each gather is a kernel); only the
    V-tbc of the next row, which updates rewrite, is left to `gather`."""
    last = functools.partial(_last_occurrence, num_envs=mem.num_envs)
    unique = last(rows, envs) if rows.ndim == 1 else jax.vmap(last)(rows, envs)
    ends = mem.ends[rows, envs]
    terminated, truncated = ends[..., TERMINATED] > 0, ends[..., TRUNCATED] > 0
    final = mem.final_value[ends[..., FINAL_SLOT], envs]
    ended = terminated | truncated
    return Draw(rows=rows, envs=envs, unique=unique, ended=ended,
                end_value=jnp.where(terminated[..., None], 0.0, final),
                own=(rows == (mem.cursor - 1) % mem.rows) & ~ended)


def draw(mem: ReplayMemory, key: jax.Array, batch_size: int, num_batches: int | None = None) -> Draw:
    """Uniform over stored (time step, environment) pairs, every agent of each ("tuple" sampling).
    randint's upper bound is exclusive, so the last row and the last environment are reachable.
    One draw of a flat pair index (not a row and an environment apart), and with `num_batches` the
    indices of all the updates of an iteration in one draw (replay's size does not change between
    them): on a GPU each random stream and each duplicate check is a kernel, once per iteration
    instead of once per update."""
    shape = (batch_size,) if num_batches is None else (num_batches, batch_size)
    pair = jax.random.randint(key, shape, 0, jnp.maximum(mem.size, 1) * mem.num_envs)
    return at(mem, pair // mem.num_envs, pair % mem.num_envs)


def next_vtbc(mem: ReplayMemory, index: Draw) -> jax.Array:
    """[B, N] V-tbc of s_{t+1} for one minibatch: the stored V-tbc of the next row while the
    episode runs, else `index.end_value`. Where `index.own`, the update bootstraps with its own
    V(s_t) from the current network instead (`vracer.sample_losses`): reading the cached V here
    would be a read of the stored V with no data path to its write-back, and XLA then copies the
    whole field on every update to keep the old one alive (benchmarks/hlo_copies.py)."""
    following = mem.visits[(index.rows + 1) % mem.rows, index.envs, :, VTBC]
    return jnp.where(index.ended[..., None], index.end_value, following)


def gather(mem: ReplayMemory, index: Draw) -> Batch:
    """The minibatch at `index` (one minibatch: [B] fields)."""
    rows, envs = index.rows, index.envs
    x, visits = mem.steps[rows, envs], mem.visits[rows, envs]  # one gather per packed array
    d, a = mem.obs_dim, mem.act_dim
    return Batch(rows=rows, envs=envs, obs=x[..., :d], action=x[..., d:d + a], mu_mean=x[..., d + a:d + 2 * a],
                 mu_std=x[..., d + 2 * a:], reward=visits[..., REWARD], next_vtbc=next_vtbc(mem, index),
                 bootstrap_own=index.own, visits=visits, unique=index.unique)


def sample(mem: ReplayMemory, key: jax.Array, batch_size: int) -> Batch:
    """One minibatch of B entries (`draw`, then `gather`)."""
    return gather(mem, draw(mem, key, batch_size))


def _last_occurrence(rows: jax.Array, envs: jax.Array, num_envs: int) -> jax.Array:
    """[B] bool: this sample is the last one in the minibatch with its (row, env). O(B^2), so that
    duplicate indices write once and count once (scatter order of duplicates is unspecified)."""
    flat = rows * num_envs + envs
    later = jnp.triu(flat[:, None] == flat[None, :], k=1)
    return ~jnp.any(later, axis=1)


def write_back(mem: ReplayMemory, batch: Batch, value, vtbc, rho, far, pi_mean, pi_std) -> ReplayMemory:
    """Store what the update learned about the sampled entries (one scatter of their `visits`);
    keep the far count incremental."""
    unique = _last_occurrence(batch.rows, batch.envs, mem.num_envs) if batch.unique is None else batch.unique
    rows = jnp.where(unique, batch.rows, mem.rows)  # out of bounds: dropped
    old = mem.visits[batch.rows, batch.envs] if batch.visits is None else batch.visits
    # One masked integer sum over [B, N], not per entry and then over B: the H100's HLO had three
    # kernels for the latter (session 57), this may fuse into one (not yet measured on a card).
    # The counts are small integers, so the result is the same bit for bit.
    delta = jnp.sum(jnp.where(unique[:, None], far.astype(jnp.int32) - old[..., FAR].astype(jnp.int32), 0))
    far = far.astype(jnp.float32)
    new = jnp.concatenate([value[..., None], vtbc[..., None], rho[..., None], far[..., None], old[..., REWARD:PI],
                           pi_mean, pi_std], -1)
    # Dropped duplicates write the old entries, so that the write depends on the read (see insert).
    new = jnp.where(unique[:, None, None], new, old)
    return mem.replace(visits=mem.visits.at[rows, batch.envs].set(new, mode="drop"),
                       far_count=mem.far_count + delta)


def _selected(select, new, old):
    return new if select is None else jnp.where(select, new, old)


def recompute_rewards(mem: ReplayMemory, reward_fn: Callable, chunk_rows: int, select=None) -> ReplayMemory:
    """Every stored reward from `reward_fn(obs, action, terminated)` ([c, E, N, D], [c, E, N, A],
    [c, E] -> [c, E, N]), chunk by chunk in place: O(capacity), for amortised callers; with
    `select` (traced bool; a sweep point's own interval) the old rewards stay where it is false. Chunks are
    read by dynamic slices and written in place: `lax.map(batch_size=...)` reshaped the whole
    observation field into chunks, a copy of it (CPU HLO: 0.9 GB per update). The shifted last
    chunk rewrites rows with the values they already have."""
    d, a = mem.obs_dim, mem.act_dim

    def chunk(start, c, index, fresh, visits):
        x = jax.lax.dynamic_slice_in_dim(mem.steps, start, c)
        terminated = jax.lax.dynamic_slice_in_dim(mem.ends, start, c)[..., TERMINATED] > 0
        old = jax.lax.dynamic_slice_in_dim(visits, start, c)[..., REWARD]
        reward = _selected(select, reward_fn(x[..., :d], x[..., d:d + a], terminated).astype(visits.dtype), old)
        return jax.lax.dynamic_update_slice(visits, reward[..., None], (start, 0, 0, REWARD))
    return mem.replace(visits=over_row_chunks(mem.rows, chunk_rows, chunk, mem.visits, min_chunks=1))


def refresh_final_values(mem: ReplayMemory, value_fn: Callable[[jax.Array], jax.Array], select=None) -> ReplayMemory:
    """Re-evaluate V(s_final) of stored truncation states with the current network (small ring)."""
    return mem.replace(final_value=_selected(select, value_fn(mem.final_obs), mem.final_value))


def vtbc_coefficients(mem: ReplayMemory, gamma) -> tuple[jax.Array, jax.Array]:
    """Vtbc_t = a_t + b_t Vtbc_{t+1} on the physical layout (chain cut at episode ends and at the
    newest row)."""
    c = jnp.minimum(1.0, mem.rho)
    newest = (jnp.arange(mem.rows) == (mem.cursor - 1) % mem.rows)[:, None, None]
    final = mem.final_value[mem.final_slot, jnp.arange(mem.num_envs)[None, :]]    # [R, E, N]
    truncated = mem.truncated[..., None]
    terminated = mem.terminated[..., None]
    value, reward = mem.value, mem.reward
    boundary_value = jnp.where(terminated, 0.0, jnp.where(truncated, final, value))
    cut = terminated | truncated | newest
    a_cut = value + c * (reward + gamma * boundary_value - value)
    a_link = value + c * (reward - value)
    return jnp.where(cut, a_cut, a_link), jnp.where(cut, 0.0, c * gamma)


def _compose(later, earlier):
    # f_earlier(f_later(x)) for affine maps x -> a + b x.
    a_later, b_later = later
    a_earlier, b_earlier = earlier
    return a_earlier + b_earlier * a_later, b_earlier * b_later


def refresh_vtbc(mem: ReplayMemory, gamma, select=None) -> ReplayMemory:
    """Recompute every V-tbc target from the cached V, rho and rewards: O(capacity), amortised.

    Rolled into chronological order (oldest row first) for a reverse associative scan, then rolled
    back; only the [R, E, N] coefficient arrays move, never the stored observations. With
    `select` false the old targets stay."""
    a, b = vtbc_coefficients(mem, gamma)
    oldest = jnp.where(mem.size < mem.rows, 0, mem.cursor)
    a, b = jnp.roll(a, -oldest, axis=0), jnp.roll(b, -oldest, axis=0)
    vtbc, _ = jax.lax.associative_scan(_compose, (a, b), reverse=True, axis=0)
    return mem.with_fields(vtbc=_selected(select, jnp.roll(vtbc, oldest, axis=0), mem.vtbc))


# Rows per chunk of the O(capacity) passes over the observations: a whole-field expression
# (`(obs - mean) / std`) makes a second replay-sized buffer, and on a GPU its temporaries made
# the 4-seed, 24-neighbour program need 48 GB for a 14 GB state (H100, session 13).
CHUNK_ROWS = 4096


def over_row_chunks(rows: int, chunk_rows: int, body, init, min_chunks: int = 8):
    """fori_loop of `body(start, c, index, fresh, carry)` over row chunks [start, start + c) of a
    replay field: at most `chunk_rows` rows and at least `min_chunks` chunks (a chunk's
    temporaries are then at most an eighth of the field). The last chunk is shifted back to end
    at `rows`; `fresh` masks out its rows that an earlier chunk had."""
    c = max(1, min(chunk_rows, -(-rows // min_chunks)))

    def step(i, carry):
        start = jnp.minimum(i * c, rows - c)
        index = start + jnp.arange(c)
        return body(start, c, index, index >= i * c, carry)
    return jax.lax.fori_loop(0, -(-rows // c), step, init)


def observation_moments(mem: ReplayMemory, chunk_rows: int = CHUNK_ROWS) -> tuple[jax.Array, jax.Array]:
    """Per-dimension mean and std over the filled rows (all environments and agents).

    Two chunked passes (sum, then squared deviations from the mean: no cancellation), so nothing
    replay-sized is allocated."""
    count = jnp.maximum(mem.size * mem.num_envs * mem.num_agents, 1)
    d = mem.obs_dim
    zero = jnp.zeros(d, mem.steps.dtype)

    def moment(centre, power):
        def body(start, c, index, fresh, total):
            x = jax.lax.dynamic_slice_in_dim(mem.steps, start, c)[..., :d]
            keep = (fresh & (index < mem.size))[:, None, None, None]
            return total + jnp.sum(jnp.where(keep, (x - centre) ** power, 0.0), axis=(0, 1, 2))
        return over_row_chunks(mem.rows, chunk_rows, body, zero) / count

    mean = moment(zero, 1)
    std = jnp.sqrt(moment(mean, 2))
    return mean, jnp.where(std < 1e-6, 1.0, std)  # constant features keep their scale


def rescale(mem: ReplayMemory, mean: jax.Array, std: jax.Array, chunk_rows: int = CHUNK_ROWS) -> ReplayMemory:
    """(obs - mean) / std, in place chunk by chunk (the loop carries the one `steps` buffer)."""
    d = mem.obs_dim

    def body(start, c, index, fresh, steps):
        x = jax.lax.dynamic_slice_in_dim(steps, start, c)[..., :d]
        x = jnp.where(fresh[:, None, None, None], (x - mean) / std, x)  # the shifted last chunk
        return jax.lax.dynamic_update_slice(steps, x, (start, 0, 0, 0))
    steps = over_row_chunks(mem.rows, chunk_rows, body, mem.steps)
    return mem.replace(steps=steps, final_obs=(mem.final_obs - mean) / std)


# ----------------------------------------------------------------------------- whole episodes (GCL)


@struct.dataclass
class Episodes:
    """Finished episodes located in replay, newest first."""
    start: jax.Array   # [K] physical row of the first step
    env: jax.Array     # [K]
    length: jax.Array  # [K] steps
    age: jax.Array     # [K] rows written since the episode's last step (0: the newest row)
    valid: jax.Array   # [K] bool: found (fewer finished episodes than asked for are stored)


def finished_episodes(mem: ReplayMemory, count: int) -> Episodes:
    """The `count` most recently finished complete episodes. O(capacity): amortised callers only.

    Works in chronological order (oldest row first). An episode whose first steps were already
    overwritten by the ring is not complete and is never returned."""
    oldest = jnp.where(mem.size < mem.rows, 0, mem.cursor)
    done = jnp.roll(mem.terminated | mem.truncated, -oldest, axis=0)          # [R, E]
    position = jnp.arange(mem.rows)[:, None]
    start = position - jnp.roll(mem.episode_step, -oldest, axis=0)            # chronological
    complete = done & (position < mem.size) & (start >= 0)
    flat = complete.reshape(-1)[::-1]                                          # newest first
    (index,) = jnp.nonzero(flat, size=count, fill_value=flat.shape[0] - 1)
    index = flat.shape[0] - 1 - index
    row, env = index // mem.num_envs, index % mem.num_envs
    valid = jnp.arange(count) < jnp.sum(flat)
    return Episodes(start=(start[row, env] + oldest) % mem.rows, env=env, length=row - start[row, env] + 1,
                    age=mem.size - 1 - row, valid=valid)


def episode_steps(mem: ReplayMemory, start: jax.Array, env: jax.Array, steps: int) -> tuple[jax.Array, jax.Array]:
    """obs [steps, N, D] and action [steps, N, A] of the episode of `env` starting at row `start`
    (rows past its length are whatever follows; mask them with the length)."""
    rows = (start + jnp.arange(steps)) % mem.rows
    x = mem.steps[rows, env]
    d, a = mem.obs_dim, mem.act_dim
    return x[..., :d], x[..., d:d + a]
