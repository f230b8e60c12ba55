"""Guided cost learning: controller fit, log-q cache, importance weights, objective, replay episodes."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from scipy import stats

from imarl_jax import distributions, gcl, networks, replay

LOW, HIGH = -1.0, 1.0
KIND = "clipped_normal"
T, N, D, A = 5, 2, 3, 1


def _network():
    return networks.PolicyValue(act_dim=A, action_low=LOW, action_high=HIGH, initial_std=0.3, widths=(4,),
                                output_scale=1.0)


def _log_prob_fn(net):
    def fn(params, obs, action):
        _, mean, std = net.apply(params, obs)
        return distributions.log_prob(KIND, action, mean, std, LOW, HIGH)
    return fn


def _demos(key, k=3, t=T):
    k1, k2 = jax.random.split(key)
    obs = jax.random.normal(k1, (k, t, N, D))
    action = jnp.clip(0.8 * jax.random.normal(k2, (k, t, N, A)), LOW, HIGH)
    return gcl.DemoData(obs=obs, action=action, length=jnp.full((k,), t, jnp.int32))


def _empty_state(net, params, demos, slots):
    bg = gcl.init_background(slots, T, N, D, A, params)
    columns = demos.num_trajectories + slots * N
    controller = gcl.Controller(weights=jnp.asarray([[0.1], [0.3], [-0.2], [0.05]]), std=jnp.asarray([0.4]))
    return gcl.GCLState(params=None, opt_state=None, controller=controller, background=bg,
                        log_q=jnp.zeros((1 + slots, columns)), num_updates=jnp.int32(0))


def _fill(state, net, demos, inserts, key, lengths=None, chunk=gcl.EPISODE_CHUNK):
    log_prob = _log_prob_fn(net)
    controller_fn = gcl.controller_log_prob(state.controller, KIND, LOW, HIGH)
    rescale = lambda x: x  # noqa: E731
    row0 = gcl.demo_columns(controller_fn, demos, rescale, chunk)
    state = state.replace(log_q=state.log_q.at[0, :row0.shape[0]].set(row0))
    for i in range(inserts):
        key, k_p, k_o, k_a = jax.random.split(key, 4)
        params = net.init(k_p, jnp.zeros((D,)))
        obs = jax.random.normal(k_o, (T, N, D))
        action = jnp.clip(0.8 * jax.random.normal(k_a, (T, N, A)), LOW, HIGH)
        length = jnp.int32(T if lengths is None else lengths[i])
        state = gcl.insert(state, obs, action, length, params, jnp.int32(i), log_prob, (controller_fn,), demos,
                           rescale, chunk=chunk)
    return state, log_prob, controller_fn


# ----------------------------------------------------------------------------- controller


def test_controller_fit_recovers_a_known_linear_controller_for_every_agent():
    """Every agent's rows carry the intercept (the reference set it for agent 0 only)."""
    rng = np.random.default_rng(0)
    m, d, a = 6000, 4, 2
    obs = rng.normal(size=(m, d)).astype(np.float32)
    weights = rng.normal(size=(d + 1, a)).astype(np.float32)
    noise = np.array([0.05, 0.2], np.float32)
    action = weights[0] + obs @ weights[1:] + noise * rng.normal(size=(m, a)).astype(np.float32)
    controller = gcl.fit_controller(jnp.asarray(obs), jnp.asarray(action), jnp.ones((m,), bool))
    np.testing.assert_allclose(controller.weights, weights, atol=0.02)
    np.testing.assert_allclose(controller.std, noise, rtol=0.05)
    # Masked rows do not count: garbage in them changes nothing.
    garbage = np.concatenate([action, 100 + np.zeros((500, a), np.float32)])
    mask = np.concatenate([np.ones(m, bool), np.zeros(500, bool)])
    padded = gcl.fit_controller(jnp.asarray(np.concatenate([obs, np.zeros((500, d), np.float32)])),
                                jnp.asarray(garbage), jnp.asarray(mask))
    np.testing.assert_allclose(padded.weights, controller.weights, atol=1e-4)


def test_controller_fit_in_chunks_with_a_transform_equals_one_fit():
    """The training fits the controller one demonstration episode at a time, rescaling each
    chunk as it goes: the same controller as one fit on the rescaled rows."""
    rng = np.random.default_rng(2)
    c, m, d, a = 5, 300, 4, 2
    obs = rng.normal(size=(c, m, d)).astype(np.float32) * 3.0 + 1.0
    action = rng.normal(size=(c, m, a)).astype(np.float32) + obs[..., :1]
    mask = rng.random((c, m)) < 0.8
    mean, std = np.float32(1.0), np.float32(3.0)
    chunked = gcl.fit_controller(jnp.asarray(obs), jnp.asarray(action), jnp.asarray(mask),
                                 transform=lambda x: (x - mean) / std)
    whole = gcl.fit_controller(jnp.asarray((obs.reshape(-1, d) - mean) / std), jnp.asarray(action.reshape(-1, a)),
                               jnp.asarray(mask.reshape(-1)))
    np.testing.assert_allclose(chunked.weights, whole.weights, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(chunked.std, whole.std, rtol=1e-5)


def test_controller_fit_survives_constant_features():
    obs = np.random.default_rng(1).normal(size=(200, 3)).astype(np.float32)
    obs[:, 1] = 0.0  # a constant feature after rescaling
    action = (0.5 + obs[:, :1]).astype(np.float32)
    controller = gcl.fit_controller(jnp.asarray(obs), jnp.asarray(action), jnp.ones((200,), bool))
    assert np.all(np.isfinite(controller.weights))
    np.testing.assert_allclose(controller.weights[:, 0], [0.5, 1.0, 0.0, 0.0], atol=1e-3)


# ----------------------------------------------------------------------------- cache


@pytest.mark.parametrize("chunk", [1, 2, gcl.EPISODE_CHUNK])
def test_cache_after_many_fifo_inserts_equals_recomputation(chunk):
    """Episodes go through the cache loops `chunk` at a time (2: the last chunk of 3 demonstrations
    and of 3 slots is shifted back over the first); the cache is the one recomputed one at a time."""
    net = _network()
    key = jax.random.PRNGKey(0)
    demos = _demos(key)
    params = net.init(key, jnp.zeros((D,)))
    state = _empty_state(net, params, demos, slots=3)
    state, log_prob, controller_fn = _fill(state, net, demos, inserts=8, key=jax.random.PRNGKey(1),
                                           lengths=[5, 3, 5, 1, 4, 5, 2, 5], chunk=chunk)
    assert int(state.background.filled) == 3 and int(state.background.cursor) == 8 % 3
    full = gcl.full_log_q(log_prob, (controller_fn,), state.background, demos, lambda x: x)
    np.testing.assert_allclose(state.log_q, full, rtol=1e-5, atol=1e-4)
    # An insert marked invalid (no finished episode was found) changes nothing at all; the
    # training used to select between two whole states instead, copying the background set.
    k_p, k_o = jax.random.split(jax.random.PRNGKey(9))
    same = gcl.insert(state, jax.random.normal(k_o, (T, N, D)), jnp.zeros((T, N, A)), jnp.int32(T),
                      net.init(k_p, jnp.zeros((D,))), jnp.int32(99), log_prob, (controller_fn,), demos,
                      lambda x: x, valid=jnp.bool_(False))
    for a, b in zip(jax.tree_util.tree_leaves(same), jax.tree_util.tree_leaves(state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_insert_many_equals_one_insert_after_another():
    """The seeding of the background set and `gcl.background_inserts > 1` insert M episodes with one
    policy snapshot at once: the same set and, on every occupied slot's row, the same cache as M
    inserts in a row (empty, partly filled and wrapped sets; episodes not found skipped)."""
    net = _network()
    demos = _demos(jax.random.PRNGKey(20))
    slots, m = 5, 5
    k_p, k_o, k_a, k_l = jax.random.split(jax.random.PRNGKey(23), 4)
    snapshot = net.init(k_p, jnp.zeros((D,)))
    obs = jax.random.normal(k_o, (m, T, N, D))
    action = jnp.clip(0.8 * jax.random.normal(k_a, (m, T, N, A)), LOW, HIGH)
    length = jax.random.randint(k_l, (m,), 1, T + 1)
    log_prob = _log_prob_fn(net)
    empty = _empty_state(net, net.init(jax.random.PRNGKey(21), jnp.zeros((D,))), demos, slots)
    controller_fn = gcl.controller_log_prob(empty.controller, KIND, LOW, HIGH)
    args = (log_prob, (controller_fn,), demos, lambda x: x)
    one = jax.jit(lambda st, o, a, l, p, ok: gcl.insert(st, o, a, l, p, jnp.int32(50), *args, valid=ok))
    at_once = jax.jit(lambda st, ok: gcl.insert_many(st, obs, action, length, snapshot, jnp.int32(50), *args,
                                                     valid=ok))
    full_log_q = jax.jit(lambda bg: gcl.full_log_q(log_prob, (controller_fn,), bg, demos, lambda x: x))
    row0 = gcl.demo_columns(controller_fn, demos, lambda x: x)
    empty = empty.replace(log_q=empty.log_q.at[0, :row0.shape[0]].set(row0))
    prefills = [net.init(jax.random.PRNGKey(30 + i), jnp.zeros((D,))) for i in range(7)]
    for prefill, valid in [(0, [1, 1, 1, 1, 1]), (0, [0, 1, 1, 0, 1]), (2, [1, 0, 0, 1, 0]), (2, [1, 1, 0, 1, 1]),
                           (7, [1, 0, 1, 1, 0]), (7, [0, 0, 0, 0, 0])]:
        state = empty
        for i in range(prefill):  # older episodes, each with a snapshot of its own
            state = one(state, obs[i % m] + 1.0, action[::-1][i % m], jnp.int32(1 + i % T), prefills[i], True)
        ok = jnp.asarray(valid, bool)
        one_by_one = state
        for i in range(m):
            one_by_one = one(one_by_one, obs[i], action[i], length[i], snapshot, ok[i])
        many = at_once(state, ok)
        for a, b in zip(jax.tree_util.tree_leaves(many.background), jax.tree_util.tree_leaves(one_by_one.background)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        occupied = np.arange(slots) < int(many.background.filled)
        rows = np.concatenate([[True], occupied])
        np.testing.assert_allclose(many.log_q[rows], one_by_one.log_q[rows], rtol=1e-6, atol=1e-5)
        full = np.asarray(full_log_q(many.background))
        columns = np.concatenate([np.ones(demos.num_trajectories, bool), np.repeat(occupied, N)])
        np.testing.assert_allclose(np.asarray(many.log_q)[rows][:, columns], full[rows][:, columns],
                                   rtol=1e-5, atol=1e-4)


def test_trajectory_log_q_and_return_use_all_steps():
    """T = 100 > 32: the reference summed only the first 32 steps of a trajectory."""
    per_step = jnp.ones((100, 3))
    np.testing.assert_allclose(gcl.trajectory_sum(per_step, jnp.int32(100)), [100.0] * 3)
    np.testing.assert_allclose(gcl.trajectory_sum(per_step, jnp.int32(40)), [40.0] * 3)
    batch = gcl.Batch(obs=jnp.ones((2, 100, 1)), action=jnp.zeros((2, 100, 1)),
                      mask=jnp.arange(100)[None, :] < jnp.asarray([[100], [70]]),
                      columns=jnp.zeros((2,), jnp.int32), slots=jnp.zeros((1,), jnp.int32))
    returns = gcl.trajectory_returns(lambda p, o, a: 0.25 * o[..., 0], None, batch)
    np.testing.assert_allclose(returns, [25.0, 17.5])


# ----------------------------------------------------------------------------- importance weights


def _clipped_density(a, mean, std):
    """float64 density of the clipped normal: tail masses on the bounds, the pdf inside."""
    if a <= LOW:
        return stats.norm.cdf((LOW - mean) / std)
    if a >= HIGH:
        return stats.norm.sf((HIGH - mean) / std)
    return stats.norm.pdf(a, mean, std)


@pytest.mark.parametrize("pooling", ["full", "minibatch"])
def test_importance_weights_against_explicit_density_products(pooling):
    net = _network()
    key = jax.random.PRNGKey(2)
    demos = _demos(key, k=2)
    state = _empty_state(net, net.init(key, jnp.zeros((D,))), demos, slots=3)
    state, _, _ = _fill(state, net, demos, inserts=2, key=jax.random.PRNGKey(3))   # 2 of 3 slots filled
    m1, m2 = 3, 2
    batch = gcl.sample_batch(jax.random.PRNGKey(4), demos, state.background, m1, m2, lambda x: x)
    log_w = gcl.log_weights(state.log_q, batch, state.background.filled, m1, m2, pooling)

    bg = state.background
    snapshots = [jax.tree_util.tree_map(lambda p, s=s: p[s], bg.snapshots) for s in range(2)]

    def density(k, obs, action):  # product over steps of explicit float64 densities
        if k == 0:
            mean = np.asarray(state.controller.mean(obs), np.float64)[:, 0]
            std = np.full(len(obs), float(state.controller.std[0]))
        else:
            _, mean, std = net.apply(snapshots[k - 1], obs)
            mean, std = np.asarray(mean, np.float64)[:, 0], np.asarray(std, np.float64)[:, 0]
        return np.prod([_clipped_density(float(action[t, 0]), mean[t], std[t]) for t in range(len(obs))])

    if pooling == "full":
        pool = [(0, m1 / (m1 + m2))] + [(k, m2 / (m1 + m2) / 2) for k in (1, 2)]
    else:
        pool = [(0, m1 / (m1 + m2))] + [(1 + int(s), 1 / (m1 + m2)) for s in batch.slots]
    for j in range(m1 + m2):
        obs, action = np.asarray(batch.obs[j]), np.asarray(batch.action[j])
        mixture = sum(alpha * density(k, obs, action) for k, alpha in pool)
        assert float(log_w[j]) == pytest.approx(-math.log(mixture), rel=1e-4, abs=1e-3)


def test_weights_and_objective_do_not_overflow_at_extreme_scales():
    """Returns of +-500 and log-probabilities of -1e4: any exp before a logsumexp would overflow."""
    log_q = jnp.asarray([[-1e4, -9000.0, -1.2e4, -1e4], [-9500.0, -1e4, -1e4, -8000.0]])
    batch = gcl.Batch(obs=jnp.zeros((4, 1, 1)), action=jnp.zeros((4, 1, 1)), mask=jnp.ones((4, 1), bool),
                      columns=jnp.arange(4), slots=jnp.zeros((2,), jnp.int32))
    log_w = gcl.log_weights(log_q, batch, jnp.int32(1), 2, 2, "full")
    returns = jnp.asarray([500.0, 480.0, -500.0, 450.0])
    value, log_z = gcl.objective(returns, log_w, 2)
    assert np.all(np.isfinite(log_w)) and np.isfinite(value) and np.isfinite(log_z)
    ref_w = -np.logaddexp(np.log(0.5) + np.asarray(log_q[0], np.float64), np.log(0.5) + np.asarray(log_q[1], np.float64))
    ref_z = np.logaddexp.reduce(ref_w + np.asarray(returns, np.float64)) - np.log(4)
    assert float(log_z) == pytest.approx(ref_z, rel=1e-6)
    assert float(value) == pytest.approx(490.0 - ref_z, rel=1e-6)
    assert np.isfinite(gcl.effective_sample_size(log_w))


def test_effective_sample_size():
    np.testing.assert_allclose(gcl.effective_sample_size(jnp.zeros(8)), 8.0, rtol=1e-6)
    np.testing.assert_allclose(gcl.effective_sample_size(jnp.asarray([0.0, -1e4, -1e4])), 1.0, rtol=1e-6)
    w = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(gcl.effective_sample_size(jnp.log(jnp.asarray(w))), w.sum() ** 2 / (w ** 2).sum(),
                               rtol=1e-5)


def test_background_share_is_the_backgrounds_part_of_z_and_its_pull_on_the_gradient():
    log_w = np.array([-5.0, -4.5, 0.5, 1.0, -np.inf])   # 2 demonstrations, 2 background, 1 outside the batch
    returns = np.array([20.0, 18.0, 3.0, 9.0, 50.0])
    is_background = np.array([False, False, True, True, True])
    terms = np.where(np.isinf(log_w), 0.0, np.exp(log_w + returns))
    expected = terms[2:].sum() / terms.sum()
    share = gcl.background_share(jnp.asarray(log_w, jnp.float32), jnp.asarray(returns, jnp.float32), jnp.asarray(is_background))
    np.testing.assert_allclose(share, expected, rtol=1e-5)
    # It is minus the objective's derivative by the background's returns, summed.
    grad = jax.grad(lambda r: gcl.objective(r, jnp.asarray(log_w, jnp.float32), 2)[0])(jnp.asarray(returns, jnp.float32))
    np.testing.assert_allclose(-np.sum(np.asarray(grad)[2:4]), expected, rtol=1e-5)
    # Tempering caps the reward's contrast: at a demonstration lead of 16 the background of
    # Walker2d (log w 5.4 above the demonstrations' at T = 1000) no longer counts; at T = 100 it does.
    lead = lambda gap: float(gcl.background_share(jnp.asarray([0.0, gap]), jnp.asarray([16.0, 0.0]),  # noqa: E731
                                                  jnp.asarray([False, True])))
    assert lead(5.4) < 1e-4 and lead(53.0) > 0.99


def test_objective_gradient_against_finite_differences():
    reward = networks.Reward(widths=(6,), output_scale=1.0)
    key = jax.random.PRNGKey(5)
    obs = jax.random.normal(key, (5, 7, 3))
    params = reward.init(key, jnp.zeros((3,)))
    batch = gcl.Batch(obs=obs, action=jnp.zeros((5, 7, 1)), mask=jnp.arange(7)[None, :] < jnp.asarray([[7], [7], [5], [7], [3]]),
                      columns=jnp.arange(5), slots=jnp.zeros((3,), jnp.int32))
    log_w = jnp.asarray([-3.0, -1.0, -2.5, 0.5, -0.7])

    def value(p):
        returns = gcl.trajectory_returns(lambda q, o, a: reward.apply(q, o), p, batch)
        return gcl.objective(returns, log_w, 2)[0]

    grads = jax.grad(value)(params)
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    flat64 = np.asarray(flat, np.float64)
    g = np.asarray(jax.flatten_util.ravel_pytree(grads)[0])
    rng = np.random.default_rng(0)
    for i in rng.choice(len(flat64), 8, replace=False):
        eps = 1e-2
        up, down = flat64.copy(), flat64.copy()
        up[i] += eps
        down[i] -= eps
        fd = (float(value(unravel(jnp.asarray(up, jnp.float32)))) - float(value(unravel(jnp.asarray(down, jnp.float32))))) / (2 * eps)
        assert g[i] == pytest.approx(fd, rel=0.05, abs=2e-3)


# ----------------------------------------------------------------------------- whole episodes in replay


def _replay_with_episodes(capacity, num_envs, lengths_per_env, steps):
    mem = replay.init(capacity, num_envs, 1, 1, 1, episode_length=10)
    counters = [0] * num_envs
    index = [0] * num_envs
    for step in range(steps):
        done = []
        for e in range(num_envs):
            counters[e] += 1
            length = lengths_per_env[e][index[e] % len(lengths_per_env[e])]
            end = counters[e] == length
            done.append(end)
            if end:
                counters[e] = 0
                index[e] += 1
        obs = jnp.full((num_envs, 1, 1), float(step))
        zeros = jnp.zeros((num_envs, 1))
        mem = replay.insert(mem, obs, obs, obs, obs + 1, zeros, zeros, jnp.asarray(done), jnp.zeros(num_envs, bool),
                            obs, zeros)
    return mem


def test_finished_episodes_newest_first_and_complete_only():
    mem = _replay_with_episodes(capacity=28, num_envs=2, lengths_per_env=[[3, 4], [5]], steps=13)
    found = replay.finished_episodes(mem, 8)
    got = [(int(e), int(s), int(n), int(a)) for e, s, n, a, v in
           zip(found.env, found.start, found.length, found.age, found.valid) if v]
    # env 0 ends at steps 2, 6, 9 (lengths 3, 4, 3), env 1 at 4, 9; newest first (ties: higher env first).
    assert got == [(1, 5, 5, 3), (0, 7, 3, 3), (0, 3, 4, 6), (1, 0, 5, 8), (0, 0, 3, 10)]
    assert int(jnp.sum(found.valid)) == 5
    obs, _ = replay.episode_steps(mem, found.start[1], found.env[1], 3)
    np.testing.assert_allclose(obs[:, 0, 0], [7.0, 8.0, 9.0])


def test_finished_episodes_skip_the_partially_overwritten_oldest():
    mem = _replay_with_episodes(capacity=6, num_envs=1, lengths_per_env=[[4]], steps=10)  # wrapped ring
    found = replay.finished_episodes(mem, 3)
    got = [(int(s), int(n)) for s, n, v in zip(found.start, found.length, found.valid) if v]
    # Steps 4..9 are stored; only the episode of steps 4..7 is complete (rows 4, 5, 0, 1).
    assert got == [(4, 4)]
    obs, _ = replay.episode_steps(mem, found.start[0], found.env[0], 4)
    np.testing.assert_allclose(obs[:, 0, 0], [4.0, 5.0, 6.0, 7.0])


def test_weight_temperature_pools_tempered_densities():
    """Temperature tau pools q_k^(1/tau) (tau = T: per-step geometric means); tau = 1 is exact."""
    log_q = jnp.asarray([[-300.0, -500.0, -350.0], [-420.0, -380.0, -600.0]])
    batch = gcl.Batch(obs=jnp.zeros((3, 1, 1)), action=jnp.zeros((3, 1, 1)), mask=jnp.ones((3, 1), bool),
                      columns=jnp.arange(3), slots=jnp.zeros((1,), jnp.int32))
    for tau in (1.0, 100.0):
        log_w = gcl.log_weights(log_q, batch, jnp.int32(1), 2, 1, "full", tau)
        q = np.asarray(log_q, np.float64) / tau
        ref = -np.logaddexp(np.log(2 / 3) + q[0], np.log(1 / 3) + q[1])
        np.testing.assert_allclose(log_w, ref, rtol=1e-6)
    tempered = gcl.log_weights(log_q, batch, jnp.int32(1), 2, 1, "full", 100.0)
    exact = gcl.log_weights(log_q, batch, jnp.int32(1), 2, 1, "full", 1.0)
    assert gcl.effective_sample_size(tempered) > gcl.effective_sample_size(exact)


def test_weight_decay_shrinks_the_reward_weights_decoupled_from_adam():
    """gcl.weight_decay: the step is Adam's direction plus wd * params, both times the learning
    rate (the same batch and gradient with and without it differ by exactly lr * wd * params)."""
    net, reward = _network(), networks.Reward(widths=(6,), output_scale=1.0)
    key = jax.random.PRNGKey(11)
    demos = _demos(key)
    state, _, _ = _fill(_empty_state(net, net.init(key, jnp.zeros((D,))), demos, slots=3), net, demos,
                        inserts=3, key=jax.random.PRNGKey(12))
    params = reward.init(key, jnp.zeros((D + A,)))
    optimizer = optax.scale_by_adam()
    state = state.replace(params=params, opt_state=optimizer.init(params))
    reward_fn = lambda p, o, a: reward.apply(p, jnp.concatenate([o, a], axis=-1))  # noqa: E731

    def step(weight_decay):
        hp = gcl.HParams(learning_rate=jnp.float32(0.01), weight_temperature=jnp.float32(1.0),
                         reward_every=jnp.int32(10), demo_batch=jnp.int32(2), background_batch=jnp.int32(2),
                         weight_decay=jnp.float32(weight_decay), demo_level=jnp.float32(0.0),
                         demo_level_weight=jnp.float32(0.0))
        new, _ = gcl.update(state, jax.random.PRNGKey(13), hp, reward_fn, optimizer, demos, lambda x: x, 2, 2, "full")
        return new.params

    plain, decayed = step(0.0), step(0.5)
    for p0, p1, p2 in zip(*(jax.tree_util.tree_leaves(t) for t in (params, plain, decayed))):
        np.testing.assert_allclose(p2, p1 - 0.01 * 0.5 * p0, rtol=1e-6, atol=1e-7)
    assert any(float(jnp.max(jnp.abs(p))) > 0 for p in jax.tree_util.tree_leaves(params))


# ----------------------------------------------------------------------------- negatives


def test_the_demo_level_anchor_holds_a_level_that_the_objective_cannot_see():
    """With every trajectory full length, L is blind to a constant added to r at every step (its
    gradient on the output bias is 0), so the level of the reward can drift (RESULTS, session 40);
    `gcl.demo_level_weight` adds weight x T x (the demonstrations' mean per-step reward - target)^2,
    checked against a float64 NumPy evaluation, and its updates take the level to the target."""
    net = _network()
    key = jax.random.PRNGKey(21)
    demos = _demos(key)
    state, _, _ = _fill(_empty_state(net, net.init(key, jnp.zeros((D,))), demos, slots=3), net, demos,
                        inserts=3, key=jax.random.PRNGKey(22))
    reward = networks.Reward(widths=(8,), output_scale=1.0)
    params = reward.init(jax.random.PRNGKey(23), jnp.zeros((D,)))
    reward_fn = lambda p, o, a: reward.apply(p, o)  # noqa: E731
    batch = gcl.sample_batch(jax.random.PRNGKey(24), demos, state.background, 3, 2, lambda x: x)
    log_w = gcl.log_weights(state.log_q, batch, state.background.filled, 3, 2, "full")

    def shifted(c, which):
        def fn(p):
            returns = gcl.trajectory_returns(lambda q, o, a: reward_fn(q, o, a) + c, p, batch)
            rewards = jnp.where(batch.mask, reward_fn(p, batch.obs, batch.action) + c, 0.0)
            objective = gcl.objective(returns, log_w, 3, batch.valid)[0]
            level = gcl.demo_level(rewards, batch.mask, 3, batch.valid)
            return objective if which == "objective" else gcl.level_penalty(level, 0.3, 2.0, T)
        return fn(params)
    assert abs(float(jax.grad(shifted)(0.0, "objective"))) < 1e-4
    level_np = float(np.mean(np.asarray(reward_fn(params, batch.obs[:3], batch.action[:3]), np.float64)))
    np.testing.assert_allclose(float(shifted(0.0, "penalty")), 2.0 * T * (level_np - 0.3) ** 2, rtol=1e-5)
    np.testing.assert_allclose(float(jax.grad(shifted)(0.0, "penalty")), 2.0 * 2.0 * T * (level_np - 0.3), rtol=1e-4)

    optimizer = optax.scale_by_adam()
    step = jax.jit(lambda g, k, hp: gcl.update(g, k, hp, reward_fn, optimizer, demos, lambda x: x, 3, 2, "full"))

    def run(weight, steps=60):
        g = state.replace(params=params, opt_state=optimizer.init(params))
        hp = gcl.HParams.from_config(type("G", (), dict(learning_rate=0.02, weight_temperature=1.0, reward_every=1,
                                                        demo_batch=3, background_batch=2, weight_decay=0.0,
                                                        demo_level=0.3, demo_level_weight=weight)))
        for i in range(steps):
            g, out = step(g, jax.random.PRNGKey(100 + i), hp)
        return float(jnp.mean(reward_fn(g.params, demos.obs, demos.action))), out
    anchored, out = run(5.0)
    free, _ = run(0.0)
    assert abs(anchored - 0.3) < 0.03 < abs(free - 0.3)
    assert abs(float(out["demo_level"]) - anchored) < 0.05   # the logged level: this minibatch's


def _with_negatives(key, slots, inserts):
    """Demonstrations, then 2 episodes of negatives (shifted actions), with their own controller;
    the cache filled by `inserts` background episodes."""
    net = _network()
    k_d, k_n, k_p = jax.random.split(key, 3)
    pos, neg = _demos(k_d, k=2), _demos(k_n, k=2)
    neg = neg.replace(action=jnp.clip(neg.action + 0.4, LOW, HIGH), length=jnp.asarray([T, 3], jnp.int32))
    demos = gcl.DemoData(obs=jnp.concatenate([pos.obs, neg.obs]), action=jnp.concatenate([pos.action, neg.action]),
                         length=jnp.concatenate([pos.length, neg.length]), negatives=2)
    params = net.init(k_p, jnp.zeros((D,)))
    state = _empty_state(net, params, demos, slots)
    negative_controller = gcl.Controller(weights=jnp.asarray([[0.4], [-0.1], [0.2], [0.0]]), std=jnp.asarray([0.6]))
    state = state.replace(negative_controller=negative_controller,
                          log_q=jnp.zeros((2 + slots, state.log_q.shape[1])))
    log_prob = _log_prob_fn(net)
    fns = tuple(gcl.controller_log_prob(c, KIND, LOW, HIGH) for c in state.controllers)
    rescale = lambda x: x  # noqa: E731
    for row, fn in enumerate(fns):
        state = state.replace(log_q=state.log_q.at[row, :demos.num_trajectories].set(gcl.demo_columns(fn, demos, rescale)))
    key = jax.random.PRNGKey(11)
    for i in range(inserts):
        key, k_p, k_o, k_a = jax.random.split(key, 4)
        obs = jax.random.normal(k_o, (T, N, D))
        action = jnp.clip(0.8 * jax.random.normal(k_a, (T, N, A)), LOW, HIGH)
        state = gcl.insert(state, obs, action, jnp.int32(T), net.init(k_p, jnp.zeros((D,))), jnp.int32(i),
                           log_prob, fns, demos, rescale)
    return net, demos, state, log_prob, fns


def test_negatives_split_from_the_demonstrations_and_cache_stays_exact():
    net, demos, state, log_prob, fns = _with_negatives(jax.random.PRNGKey(5), slots=3, inserts=5)
    assert demos.num_trajectories == 4 * N and demos.num_demo_trajectories == 2 * N
    pos, neg = demos.split()
    assert pos.obs.shape[0] == 2 and neg.obs.shape[0] == 2 and int(neg.length[1]) == 3
    assert gcl.DemoData(obs=pos.obs, action=pos.action, length=pos.length).split()[1] is None
    assert state.log_q.shape == (2 + 3, 4 * N + 3 * N)
    np.testing.assert_allclose(state.log_q, gcl.full_log_q(log_prob, fns, state.background, demos, lambda x: x),
                               rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("pooling", ["full", "minibatch"])
def test_negatives_join_the_partition_function_with_their_controller_in_the_pool(pooling):
    net, demos, state, _, _ = _with_negatives(jax.random.PRNGKey(6), slots=3, inserts=2)
    m1, m2, m3 = 3, 2, 2
    batch = gcl.sample_batch(jax.random.PRNGKey(4), demos, state.background, m1, m2, lambda x: x, negative_batch=m3)
    columns = np.asarray(batch.columns)
    assert np.all(columns[:m1] < demos.num_demo_trajectories)            # demonstrations only
    assert np.all((columns[m1:m1 + m3] >= demos.num_demo_trajectories) & (columns[m1:m1 + m3] < demos.num_trajectories))
    assert np.all(columns[m1 + m3:] >= demos.num_trajectories)          # background
    for j in range(m1 + m3):   # each row is the trajectory its column names, mask from its length
        episode, agent = divmod(int(columns[j]), N)
        np.testing.assert_array_equal(batch.obs[j], demos.obs[episode, :, agent])
        assert int(batch.mask[j].sum()) == int(demos.length[episode])
    # The draws of the demonstrations and background are those of a run without negatives.
    plain = gcl.sample_batch(jax.random.PRNGKey(4), demos.replace(negatives=2), state.background, m1, m2, lambda x: x)
    np.testing.assert_array_equal(plain.columns, np.concatenate([columns[:m1], columns[m1 + m3:]]))

    log_w = gcl.log_weights(state.log_q, batch, state.background.filled, m1, m2, pooling, negative_batch=m3)
    snapshots = [jax.tree_util.tree_map(lambda p, s=s: p[s], state.background.snapshots) for s in range(2)]

    def density(k, obs, action, length):  # float64 product over the valid steps
        if k < 2:
            c = state.controllers[k]
            mean, std = np.asarray(c.mean(obs), np.float64)[:, 0], np.full(len(obs), float(c.std[0]))
        else:
            _, mean, std = net.apply(snapshots[k - 2], obs)
            mean, std = np.asarray(mean, np.float64)[:, 0], np.asarray(std, np.float64)[:, 0]
        return np.prod([_clipped_density(float(action[t, 0]), mean[t], std[t]) for t in range(length)])

    m = m1 + m2 + m3
    if pooling == "full":
        pool = [(0, m1 / m), (1, m3 / m)] + [(k, m2 / m / 2) for k in (2, 3)]
    else:
        pool = [(0, m1 / m), (1, m3 / m)] + [(2 + int(s), 1 / m) for s in batch.slots]
    for j in range(m):
        obs, action = np.asarray(batch.obs[j]), np.asarray(batch.action[j])
        mixture = sum(alpha * density(k, obs, action, int(batch.mask[j].sum())) for k, alpha in pool)
        assert float(log_w[j]) == pytest.approx(-math.log(mixture), rel=1e-4, abs=1e-3)


def test_a_reward_update_with_negatives_reports_their_return_apart():
    net, demos, state, _, _ = _with_negatives(jax.random.PRNGKey(7), slots=3, inserts=3)
    reward_net = networks.Reward(widths=(8,), output_scale=1.0)
    params = reward_net.init(jax.random.PRNGKey(0), jnp.zeros((D,)))
    optimizer = optax.scale_by_adam()
    state = state.replace(params=params, opt_state=optimizer.init(params))
    reward_fn = lambda p, o, a: reward_net.apply(p, o)  # noqa: E731
    hp = gcl.HParams.from_config(type("G", (), dict(learning_rate=1e-3, weight_temperature=1.0, reward_every=1,
                                                    demo_batch=3, background_batch=2, weight_decay=0.0,
                                                    demo_level=0.0, demo_level_weight=0.0)))
    key = jax.random.PRNGKey(8)
    new, out = gcl.update(state, key, hp, reward_fn, optimizer, demos, lambda x: x, 3, 2, "full", negative_batch=2)
    batch = gcl.sample_batch(key, demos, state.background, 3, 2, lambda x: x, negative_batch=2)
    returns = gcl.trajectory_returns(reward_fn, params, batch)
    np.testing.assert_allclose(out["demo_return"], jnp.mean(returns[:3]), rtol=1e-5)
    np.testing.assert_allclose(out["negative_return"], jnp.mean(returns[3:5]), rtol=1e-5)
    np.testing.assert_allclose(out["background_return"], jnp.mean(returns[5:]), rtol=1e-5)
    log_w = gcl.log_weights(state.log_q, batch, state.background.filled, 3, 2, "full", negative_batch=2)
    expected, _ = gcl.objective(returns, log_w, 3)
    np.testing.assert_allclose(out["objective"], expected, rtol=1e-5)
    assert int(new.num_updates) == 1
