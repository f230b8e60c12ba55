"""Replay memory: ring writes, V-tbc targets against a float64 sequential reference, far counts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imarl_jax import replay

E, N, D, A = 2, 3, 4, 2


def fill(mem, steps, rng, term_at=(), trunc_at=()):
    """Insert `steps` rows with random data; returns the memory and the chronological log."""
    log = []
    for t in range(steps):
        obs = rng.normal(size=(E, N, D)).astype(np.float32)
        reward = rng.normal(size=(E, N)).astype(np.float32)
        value = rng.normal(size=(E, N)).astype(np.float32)
        term = np.array([(t, e) in term_at for e in range(E)])
        trunc = np.array([(t, e) in trunc_at for e in range(E)])
        final_obs = rng.normal(size=(E, N, D)).astype(np.float32)
        final_value = rng.normal(size=(E, N)).astype(np.float32)
        mem = replay.insert(mem, obs, np.zeros((E, N, A), np.float32), np.zeros((E, N, A), np.float32),
                            np.ones((E, N, A), np.float32), reward, value, term, trunc, final_obs, final_value)
        log.append(dict(reward=reward, value=value, term=term, trunc=trunc, final_value=final_value))
    return mem, log


def reference_vtbc(log, rho, gamma):
    """Sequential float64 V-tbc over the chronological log of the retained rows."""
    t_len = len(log)
    out = np.zeros((t_len, E, N))
    for e in range(E):
        nxt = None
        for t in reversed(range(t_len)):
            r, v = log[t]["reward"][e].astype(np.float64), log[t]["value"][e].astype(np.float64)
            c = np.minimum(1.0, rho[t][e])
            if log[t]["term"][e]:
                boot = 0.0
            elif log[t]["trunc"][e]:
                boot = log[t]["final_value"][e].astype(np.float64)
            elif t == t_len - 1:
                boot = v  # newest row: its successor is not stored yet
            else:
                boot = nxt
            out[t, e] = v + c * (r + gamma * boot - v)
            nxt = out[t, e]
    return out


@pytest.mark.parametrize("steps", [7, 13, 29])  # not full, full with wrap, wrapped more than once
def test_vtbc_refresh_matches_sequential_reference(steps):
    rng = np.random.default_rng(steps)
    mem = replay.init(capacity=20, num_envs=E, num_agents=N, obs_dim=D, act_dim=A, episode_length=4)  # 10 rows
    term = {(2, 0), (11, 1), (17, 0)}
    trunc = {(5, 1), (8, 0), (15, 1), (22, 0), (25, 1)}
    mem, log = fill(mem, steps, rng, term, trunc)
    rho = rng.uniform(0.2, 2.0, size=mem.rho.shape).astype(np.float32)
    mem = mem.with_fields(rho=jnp.asarray(rho))
    gamma = 0.9
    got = np.asarray(replay.refresh_vtbc(mem, gamma).vtbc)
    rows = mem.rows
    kept = log[-rows:] if steps > rows else log
    physical = [(steps - len(kept) + i) % rows for i in range(len(kept))]
    ref = reference_vtbc(kept, [rho[p] for p in physical], gamma)
    np.testing.assert_allclose(got[physical], ref, rtol=1e-5, atol=1e-5)


def test_insert_wraps_without_rolling_and_tracks_size():
    mem = replay.init(capacity=8, num_envs=E, num_agents=N, obs_dim=D, act_dim=A, episode_length=100)
    rng = np.random.default_rng(0)
    mem, log = fill(mem, 6, rng)
    assert int(mem.size) == 4 and int(mem.cursor) == 2
    np.testing.assert_array_equal(np.asarray(mem.reward[0]), log[4]["reward"])  # row 0 overwritten by step 4
    np.testing.assert_array_equal(np.asarray(mem.reward[3]), log[3]["reward"])


def test_next_vtbc_of_samples_uses_boundaries():
    mem = replay.init(capacity=8, num_envs=E, num_agents=N, obs_dim=D, act_dim=A, episode_length=2)
    rng = np.random.default_rng(1)
    mem, log = fill(mem, 3, rng, term_at={(0, 0)}, trunc_at={(1, 1)})
    mem = replay.refresh_vtbc(mem, 0.9)
    index = replay.at(mem, jnp.asarray([0, 0, 1, 1, 2]), jnp.asarray([0, 1, 0, 1, 0]))
    nv, own = np.asarray(replay.next_vtbc(mem, index)), index.own
    np.testing.assert_allclose(nv[0], 0.0)                                 # terminal
    np.testing.assert_allclose(nv[1], np.asarray(mem.vtbc[1, 1]))          # linked to the next row
    np.testing.assert_allclose(nv[3], log[1]["final_value"][1])            # truncated: V(s_final)
    # Newest row: the update bootstraps with the network's V(s_t) (vracer.sample_losses).
    np.testing.assert_array_equal(np.asarray(own), [False, False, False, False, True])


def test_sampling_reaches_every_row_and_environment():
    # SPEC 9: floor(U (N - 1)) never picked the last agent. Here every (row, env) must be drawn,
    # and every agent of a drawn step is in the batch.
    mem = replay.init(capacity=12, num_envs=3, num_agents=N, obs_dim=D, act_dim=A, episode_length=100)
    mem = mem.replace(size=jnp.int32(4))
    batch = replay.sample(mem, jax.random.PRNGKey(0), 4000)
    pairs = set(zip(np.asarray(batch.rows).tolist(), np.asarray(batch.envs).tolist()))
    assert pairs == {(r, e) for r in range(4) for e in range(3)}
    assert batch.obs.shape == (4000, N, D)


def test_far_count_stays_equal_to_a_recount():
    rng = np.random.default_rng(2)
    mem = replay.init(capacity=16, num_envs=E, num_agents=N, obs_dim=D, act_dim=A, episode_length=100)
    mem, _ = fill(mem, 5, rng)
    key = jax.random.PRNGKey(0)
    write = jax.jit(replay.write_back)
    for i in range(60):
        key, k1, k2 = jax.random.split(key, 3)
        batch = replay.sample(mem, k1, 6)  # small memory: duplicate indices are common
        if i % 2:  # the write-back finds the duplicates itself, or takes `draw`'s
            batch = batch.replace(unique=None)
        far = jax.random.bernoulli(k2, 0.4, (6, N))
        zeros = jnp.zeros((6, N))
        mem = write(mem, batch, zeros, zeros, zeros, far, jnp.zeros((6, N, A)), jnp.ones((6, N, A)))
        if i % 7 == 0:  # overwrites remove far samples from the count too
            mem, _ = fill(mem, 1, rng)
        recount = int(jnp.sum(mem.far[: int(mem.size)]))
        assert int(mem.far_count) == recount
    assert int(mem.far_count) > 0


def test_minibatches_drawn_at_once_are_uniform_and_mark_their_duplicates_like_one_draw():
    """`draw` with U minibatches (training draws all the updates of an iteration at once): each
    minibatch's `unique` is what one draw would mark (the last sample of each (row, env)), and the
    pairs are uniform over the stored ones, the last row and environment included."""
    mem = replay.init(capacity=12, num_envs=3, num_agents=N, obs_dim=D, act_dim=A, episode_length=100)
    mem = mem.replace(size=jnp.int32(4))
    index = replay.draw(mem, jax.random.PRNGKey(1), 5, 2000)
    rows, envs, unique = (np.asarray(x) for x in (index.rows, index.envs, index.unique))
    assert rows.shape == envs.shape == unique.shape == (2000, 5)
    for r, e, u in zip(rows[:50], envs[:50], unique[:50]):
        flat = (r * 3 + e).tolist()
        np.testing.assert_array_equal(u, [flat[i] not in flat[i + 1:] for i in range(5)])
    assert not unique.all()  # 12 pairs, 5 draws: duplicates happen
    counts = np.bincount((rows * 3 + envs).ravel(), minlength=12)
    assert counts.shape == (12,) and counts.min() > 0.9 * counts.mean() and counts.max() < 1.1 * counts.mean()


@pytest.mark.parametrize("chunk_rows", [3, 4, 100])
def test_chunked_moments_and_rescaling_against_numpy(chunk_rows):
    """Over a partly filled ring of 40 rows, chunks of 3 (the last one shifted back over rows
    already done), 4 (dividing the rows) and 5 (asked for 100: at least 8 chunks) give the
    float64 moments and rescale every row exactly once."""
    rng = np.random.default_rng(4)
    mem = replay.init(capacity=80, num_envs=E, num_agents=N, obs_dim=D, act_dim=A, episode_length=100)
    mem, _ = fill(mem, 27, rng)
    mem = mem.with_fields(obs=mem.obs + 50.0)  # a large offset: sums of squares would cancel
    mean, std = replay.observation_moments(mem, chunk_rows)
    filled = np.asarray(mem.obs[:27]).reshape(-1, D).astype(np.float64)
    np.testing.assert_allclose(np.asarray(mean), filled.mean(0), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(std), filled.std(0), rtol=1e-4)
    scaled = replay.rescale(mem, mean, std, chunk_rows)
    expected = (np.asarray(mem.obs, np.float64) - np.asarray(mean)) / np.asarray(std)
    np.testing.assert_allclose(np.asarray(scaled.obs), expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(scaled.final_obs),
                               (np.asarray(mem.final_obs, np.float64) - np.asarray(mean)) / np.asarray(std), rtol=1e-5, atol=1e-5)


def test_rescaling_uses_filled_rows_only():
    rng = np.random.default_rng(3)
    mem = replay.init(capacity=20, num_envs=E, num_agents=N, obs_dim=D, act_dim=A, episode_length=100)
    mem, _ = fill(mem, 6, rng)
    mean, std = replay.observation_moments(mem)
    filled = np.asarray(mem.obs[:6]).reshape(-1, D).astype(np.float64)
    np.testing.assert_allclose(np.asarray(mean), filled.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(std), filled.std(0), rtol=1e-5)
    scaled = replay.rescale(mem, mean, std)
    np.testing.assert_allclose(np.asarray(scaled.obs[:6]).reshape(-1, D).mean(0), 0.0, atol=1e-5)


def test_insert_writes_visits_only_after_the_far_count_read():
    """Without the barrier the GPU compiler duplicated the read of the overwritten row into a
    fusion with no data path to the in-place write, and copied the whole `visits` field twice per
    iteration (RESULTS session 58); the CPU HLO shows no copy either way, so this checks the
    program's structure: the write takes the field from a barrier that also holds the count."""
    mem = replay.init(capacity=16, num_envs=E, num_agents=N, obs_dim=D, act_dim=A, episode_length=100)
    z = lambda *shape: np.zeros(shape, np.float32)  # noqa: E731
    flags = np.zeros(E, bool)
    args = (mem, z(E, N, D), z(E, N, A), z(E, N, A), z(E, N, A), z(E, N), z(E, N), flags, flags,
            z(E, N, D), z(E, N))
    closed = jax.make_jaxpr(replay.insert)(*args)
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(args)[0]]
    visits_in = closed.jaxpr.invars[next(i for i, p in enumerate(paths) if p.endswith(".visits"))]
    barriers = [e for e in closed.jaxpr.eqns if e.primitive.name == "optimization_barrier"]
    barrier = next((e for e in barriers if visits_in in e.invars), None)
    assert barrier is not None, "no optimization barrier holds `visits` before its write"
    visits_out = barrier.outvars[barrier.invars.index(visits_in)]
    field = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(mem)[0]].index(".visits")
    result = closed.jaxpr.outvars[field]
    writer = next(e for e in closed.jaxpr.eqns if result in e.outvars)
    assert visits_out in writer.invars and visits_in not in writer.invars  # the raw field is never written
