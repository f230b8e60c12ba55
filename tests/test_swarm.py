"""The swarm environment against SPEC sections 1 and 2 (hand-built geometries, float64 references)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import swarm
from envs.schema import ConfigError

DEG = math.pi / 180


def state_of(positions, headings, t=0):
    headings = np.asarray(headings, np.float64)
    headings = headings / np.linalg.norm(headings, axis=-1, keepdims=True)
    return swarm.SwarmState(positions=jnp.asarray(positions, jnp.float32),
                            headings=jnp.asarray(headings, jnp.float32), t=jnp.int32(t))


# ----------------------------------------------------------------------------- order parameters

def test_ring_mill_has_full_rotation_and_no_polarization():
    n = 24
    angle = np.linspace(0, 2 * np.pi, n, endpoint=False)
    positions = np.stack([np.cos(angle), np.sin(angle), np.zeros(n)], -1) * 5 + np.array([3.0, -2.0, 1.0])
    headings = np.stack([-np.sin(angle), np.cos(angle), np.zeros(n)], -1)
    assert float(swarm.rotation(jnp.asarray(positions), jnp.asarray(headings))) == pytest.approx(1.0, abs=1e-5)
    assert float(swarm.polarization(jnp.asarray(headings))) == pytest.approx(0.0, abs=1e-5)


def test_parallel_school_is_fully_polarized():
    rng = np.random.default_rng(0)
    positions = rng.normal(size=(25, 3))
    headings = np.tile(np.array([[0.0, 0.6, 0.8]]), (25, 1))
    assert float(swarm.polarization(jnp.asarray(headings))) == pytest.approx(1.0, abs=1e-6)
    r = float(swarm.rotation(jnp.asarray(positions), jnp.asarray(headings)))
    assert r < 0.5


def test_order_parameters_batch_over_leading_axes():
    rng = np.random.default_rng(1)
    positions = rng.normal(size=(4, 7, 10, 3))
    headings = rng.normal(size=(4, 7, 10, 3))
    headings /= np.linalg.norm(headings, axis=-1, keepdims=True)
    r = swarm.rotation(jnp.asarray(positions), jnp.asarray(headings))
    assert r.shape == (4, 7)
    assert float(r[2, 3]) == pytest.approx(float(swarm.rotation(jnp.asarray(positions[2, 3]), jnp.asarray(headings[2, 3]))), rel=1e-5)


def test_school_geometry_against_float64():
    """Radius and nearest-neighbour spacing (which tell a tight mill from a wide one of the same
    rotation, RESULTS session 13) against float64 NumPy, batched, and exact on a ring."""
    rng = np.random.default_rng(2)
    positions = rng.normal(size=(3, 5, 11, 3)) * 4.0 + 20.0
    centred = positions - positions.mean(axis=-2, keepdims=True)
    radius = np.linalg.norm(centred, axis=-1).mean(-1)
    dist = np.linalg.norm(positions[..., None, :, :] - positions[..., :, None, :], axis=-1)
    dist[..., np.arange(11), np.arange(11)] = np.inf
    np.testing.assert_allclose(np.asarray(swarm.school_radius(jnp.asarray(positions, jnp.float32))), radius, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(swarm.nearest_distance(jnp.asarray(positions, jnp.float32))),
                               dist.min(-1).mean(-1), rtol=1e-5)
    n = 24
    angle = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([np.cos(angle), np.sin(angle), np.zeros(n)], -1) * 5.0
    assert float(swarm.school_radius(jnp.asarray(ring))) == pytest.approx(5.0, rel=1e-5)
    assert float(swarm.nearest_distance(jnp.asarray(ring))) == pytest.approx(10 * np.sin(np.pi / n), rel=1e-5)
    env = envs.make("swarm")
    state, _ = env.reset(jax.random.PRNGKey(0))
    info = env.step(state, jnp.zeros((env.num_agents, 2)), jax.random.PRNGKey(1))[-1]
    assert set(info) == set(env.info_keys) == set(swarm.ORDER_PARAMETERS)


def test_random_headings_give_low_order():
    env = envs.make("swarm")
    keys = jax.random.split(jax.random.PRNGKey(0), 200)
    states = jax.jit(jax.vmap(lambda k: env.reset(k)[0]))(keys)
    p = float(jnp.mean(swarm.polarization(states.headings)))
    r = float(jnp.mean(swarm.rotation(states.positions, states.headings)))
    assert 0.12 < p < 0.25 and 0.1 < r < 0.22  # SPEC: about 0.18 and 0.15 for N = 25


# ----------------------------------------------------------------------------- zone rules

ZONE = swarm.Zone.from_params(swarm.SwarmParams())  # r_r 0.6, r_o 2.6, r_a 17.6, alpha 4.49


def desired(positions, headings):
    s = state_of(positions, headings)
    return np.asarray(swarm.desired_direction(s.positions, s.headings, ZONE))


def test_repulsion_has_priority_and_needs_no_visibility():
    # Fish 1 is behind fish 0 (in its blind cone) but within r_r; fish 2 would attract along +y.
    d = desired([[0, 0, 0], [-0.3, 0, 0], [0, 5, 0]], [[1, 0, 0], [1, 0, 0], [1, 0, 0]])
    np.testing.assert_allclose(d[0], [1, 0, 0], atol=1e-6)


def test_blind_cone_hides_neighbours_behind():
    heading = [[1, 0, 0]] * 3
    # Neighbour straight behind in the attraction zone: not visible, so keep the heading.
    d = desired([[0, 0, 0], [-5, 0.1, 0], [-40, 0, 0]], heading)
    np.testing.assert_allclose(d[0], [1, 0, 0], atol=1e-6)
    # Rotated out of the blind cone (122 degrees from the heading, half field of view 128.6): attracts.
    d = desired([[0, 0, 0], [-5, 8, 0], [-40, 0, 0]], heading)
    np.testing.assert_allclose(d[0], np.array([-5, 8, 0]) / np.hypot(5, 8), atol=1e-6)


def test_orientation_and_attraction_are_averaged():
    positions = [[0, 0, 0], [0, 1.5, 0], [10, 0, 0], [0, 0, 10]]
    headings = [[1, 0, 0], [0, 0, 1], [1, 0, 0], [0, 1, 0]]
    d = desired(positions, headings)
    o = np.array([0, 0, 1.0])
    a = np.array([1, 0, 1.0]) / math.sqrt(2)
    expected = 0.5 * (o + a)
    np.testing.assert_allclose(d[0], expected / np.linalg.norm(expected), atol=1e-6)


def test_orientation_only_and_no_neighbours():
    # Only an orientation neighbour: follow its heading; beyond r_a: keep own heading.
    d = desired([[0, 0, 0], [1.0, 0, 0], [100, 0, 0]], [[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    np.testing.assert_allclose(d[0], [0, 1, 0], atol=1e-6)
    np.testing.assert_allclose(d[2], [0, 0, 1], atol=1e-6)


def test_perception_mask_restricts_whom_a_fish_reacts_to():
    # Fish 0 sees an orientation neighbour (1, heading +y) and an attractor far along +z (2).
    positions, headings = [[0, 0, 0], [1.5, 0, 0], [0, 0, 10]], [[1, 0, 0], [0, 1, 0], [1, 0, 0]]
    s = state_of(positions, headings)
    full = np.asarray(swarm.desired_direction(s.positions, s.headings, ZONE))
    everyone = np.asarray(swarm.desired_direction(s.positions, s.headings, ZONE, jnp.ones((3, 3), bool)))
    np.testing.assert_array_equal(full, everyone)
    # Only the nearest neighbour perceived: fish 0 follows fish 1's heading and ignores fish 2.
    nearest = swarm.nearest_mask(s.positions, 1)
    np.testing.assert_array_equal(np.asarray(nearest[0]), [False, True, False])
    only = np.asarray(swarm.desired_direction(s.positions, s.headings, ZONE, nearest))
    np.testing.assert_allclose(only[0], [0, 1, 0], atol=1e-6)
    assert not np.allclose(full[0], only[0], atol=1e-3)


def test_nearest_mask_picks_the_observed_neighbours():
    env = envs.make("swarm")
    state, _ = env.reset(jax.random.PRNGKey(5))
    mask = np.asarray(swarm.nearest_mask(state.positions, 7))
    x = np.asarray(state.positions, np.float64)
    d = np.linalg.norm(x[:, None] - x[None], axis=-1) + np.diag(np.full(len(x), np.inf))
    expected = np.zeros_like(mask)
    np.put_along_axis(expected, np.argsort(d, axis=1)[:, :7], True, axis=1)
    np.testing.assert_array_equal(mask, expected)
    # The observation's distance kernel is that of exactly these neighbours, nearest first.
    width = 0.33 * 17.6
    kernel = np.exp(-0.5 * (np.sort(d, axis=1)[:, :7] / width) ** 2) / np.sqrt(2 * np.pi * width ** 2)
    np.testing.assert_allclose(np.asarray(env.observe(state))[:, :7], kernel, rtol=1e-4)
    # Seeing the N - 1 nearest is seeing everyone: the restricted expert is the expert.
    small = envs.make("swarm", episode_length=50)
    key = jax.random.PRNGKey(6)
    everyone = swarm.rollout_expert(small, key, record=False)["rotation"]
    nearest_all = swarm.rollout_expert(small, key, record=False, nearest=24)["rotation"]
    np.testing.assert_array_equal(np.asarray(everyone), np.asarray(nearest_all))


def test_turn_is_limited_and_handles_antiparallel():
    u = jnp.asarray([[1.0, 0, 0], [1.0, 0, 0], [0, 0, 1.0]])
    d = jnp.asarray([[0, 1.0, 0], [-1.0, 0, 0], [0, math.sin(2 * DEG), math.cos(2 * DEG)]])
    new = swarm.turn_towards(u, d, 4 * DEG)
    angles = np.asarray(swarm.angle_between(u, new))
    np.testing.assert_allclose(angles, [4 * DEG, 4 * DEG, 2 * DEG], atol=1e-6)
    np.testing.assert_allclose(np.asarray(new[2]), np.asarray(d[2]), atol=1e-6)  # within the limit: take d
    assert np.all(np.isfinite(np.asarray(new)))
    assert float(new[0, 1]) > 0  # rotated towards d in the plane of (u, d)


def test_expert_never_turns_more_than_four_degrees():
    env = envs.make("swarm", num_fish=25, episode_length=300)
    key = jax.random.PRNGKey(3)
    state, _ = env.reset(key)

    def body(s, k):
        new = env.expert_heading(s, k)
        angle = swarm.angle_between(s.headings, new)
        return swarm.SwarmState(s.positions + 0.3 * new, new, s.t + 1), angle

    _, angles = jax.lax.scan(body, state, jax.random.split(key, 300))
    assert float(jnp.max(angles)) <= 4 * DEG + 1e-5
    assert float(jnp.mean(angles > 3.9 * DEG)) > 0.1  # the limit is actually reached


# ----------------------------------------------------------------------------- actions and poles

def test_recorded_expert_action_reproduces_next_heading_through_step():
    env = envs.make("swarm")
    state, _ = env.reset(jax.random.PRNGKey(5))

    @jax.jit
    def check(state, k):
        action, nxt, *_ = env.expert_step(state, k)
        stepped, *_ = env.step(state, action)
        inside = jnp.all(jnp.abs(action) <= env.action_high, axis=-1)
        err = jnp.abs(stepped.headings - env.expert_heading(state, k)).max(axis=-1)
        return nxt, jnp.max(jnp.where(inside, err, 0.0)), jnp.sum(inside)

    for i in range(20):  # walk a bit so headings are correlated, as in real episodes
        state, err, inside = check(state, jax.random.PRNGKey(100 + i))
        assert float(err) < 1e-5
        assert int(inside) > 0


def test_step_clips_actions_to_the_box():
    env = envs.make("swarm", num_fish=3, num_neighbours=2)
    state = state_of([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[1, 0, 0.1], [0, 1, 0], [0, 0.5, 1]])
    big, *_ = env.step(state, jnp.full((3, 2), 1.0))
    edge, *_ = env.step(state, jnp.full((3, 2), env.action_high))
    np.testing.assert_allclose(np.asarray(big.headings), np.asarray(edge.headings), atol=1e-7)


def test_pole_crossing_reflects_without_nan():
    # Heading 1 degree from the north pole, pushed 4 degrees further in theta (towards and past
    # the pole): the polar angle is reflected and the azimuth flips by pi.
    theta, phi = 1 * DEG, 0.3
    u = swarm.from_spherical(jnp.asarray([theta]), jnp.asarray([phi]))
    new = swarm.apply_action(u, jnp.asarray([[0.0, -4 * DEG]]))
    assert float(swarm.polar_angle(new)[0]) == pytest.approx(3 * DEG, abs=1e-5)
    assert float(swarm.wrap_angle(swarm.azimuth(new)[0] - phi)) == pytest.approx(math.pi, abs=1e-4)
    exactly_on_pole = swarm.apply_action(jnp.asarray([[0.0, 0.0, 1.0]]), jnp.asarray([[0.05, 0.05]]))
    assert np.all(np.isfinite(np.asarray(exactly_on_pole)))
    assert float(swarm.angle_between(jnp.asarray([0.0, 0.0, 1.0]), exactly_on_pole[0])) == pytest.approx(0.05, abs=1e-5)


def test_long_random_rollout_near_the_poles_has_no_nan():
    env = envs.make("swarm", num_fish=10, episode_length=2000)
    state, _ = env.reset(jax.random.PRNGKey(0))
    # Start every fish within a degree of a pole and push theta hard both ways.
    polar = jnp.where(jnp.arange(10)[:, None] % 2 == 0, 1.0, -1.0) * jnp.asarray([0.0, 0.0, 1.0])
    state = state.replace(headings=swarm.normalise(polar + 0.01 * state.headings))

    def body(s, k):
        action = jax.random.uniform(k, (10, 2), minval=-0.1, maxval=0.1)
        s, obs, reward, *_ = env.step(s, action)
        return s, (obs, reward, s.headings)

    _, (obs, reward, headings) = jax.lax.scan(body, state, jax.random.split(jax.random.PRNGKey(1), 2000))
    assert np.all(np.isfinite(np.asarray(obs))) and np.all(np.isfinite(np.asarray(reward)))
    np.testing.assert_allclose(np.linalg.norm(np.asarray(headings), axis=-1), 1.0, atol=1e-5)


# ----------------------------------------------------------------------------- observation

def reference_observation(positions, headings, k, r_a):
    """float64 NumPy version of SPEC section 2's observation."""
    x = np.asarray(positions, np.float64)
    u = np.asarray(headings, np.float64)
    n = len(x)
    out = np.zeros((n, 5 * k))
    az = lambda v: np.arctan2(v[1], v[0])  # noqa: E731
    pol = lambda v: np.arccos(np.clip(v[2], -1, 1))  # noqa: E731
    wrap = lambda a: np.pi - np.mod(np.pi - a, 2 * np.pi)  # noqa: E731
    width = 0.33 * r_a
    for i in range(n):
        dist = np.linalg.norm(x - x[i], axis=1)
        dist[i] = np.inf
        for slot, j in enumerate(np.argsort(dist, kind="stable")[:k]):
            e = (x[j] - x[i]) / dist[j]
            out[i, slot] = np.exp(-0.5 * (dist[j] / width) ** 2) / np.sqrt(2 * np.pi * width ** 2)
            out[i, k + slot] = wrap(az(e) - az(u[i]))
            out[i, 2 * k + slot] = pol(e) - pol(u[i])
            out[i, 3 * k + slot] = wrap(az(u[j]) - az(u[i]))
            out[i, 4 * k + slot] = pol(u[j]) - pol(u[i])
    return out


def test_fast_atan2_against_float64_with_signed_zeros_and_branch_cut():
    rng = np.random.default_rng(3)
    y = (rng.normal(size=20000) * rng.choice([1e-4, 1.0, 1e4], 20000)).astype(np.float32)
    x = rng.normal(size=20000).astype(np.float32)
    edge_y = np.asarray([0.0, -0.0, 0.0, -0.0, 1.0, -1.0, 0.0, 1.0, 1e-30, -1e-30], np.float32)
    edge_x = np.asarray([1.0, 1.0, -1.0, -1.0, 0.0, 0.0, 0.0, 1.0, -1.0, -1.0], np.float32)
    y, x = np.concatenate([y, edge_y]), np.concatenate([x, edge_x])
    ref = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    got = np.asarray(jax.jit(swarm.atan2)(jnp.asarray(y), jnp.asarray(x)))
    np.testing.assert_allclose(got, ref, rtol=0, atol=5e-7)


def test_observation_features_on_a_hand_built_geometry():
    env = envs.make("swarm", num_fish=3, num_neighbours=2)
    # Fish 0 at the origin heading +x; fish 1 at (1, 1, 0) heading +y; fish 2 at (0, 0, 3) heading +z.
    s = state_of([[0, 0, 0], [1, 1, 0], [0, 0, 3]], [[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    obs = np.asarray(env.observe(s))
    assert obs.shape == (3, 10)
    width = 0.33 * 17.6
    kern = lambda d: math.exp(-0.5 * (d / width) ** 2) / math.sqrt(2 * math.pi * width ** 2)  # noqa: E731
    # Nearest neighbour of fish 0 is fish 1 (distance sqrt 2), then fish 2 (distance 3).
    np.testing.assert_allclose(obs[0, 0:2], [kern(math.sqrt(2)), kern(3.0)], rtol=1e-5)
    np.testing.assert_allclose(obs[0, 2:4], [math.pi / 4, 0.0], atol=1e-6)          # bearing azimuth
    np.testing.assert_allclose(obs[0, 4:6], [0.0, -math.pi / 2], atol=1e-6)         # bearing polar
    np.testing.assert_allclose(obs[0, 6:8], [math.pi / 2, 0.0], atol=1e-6)          # heading azimuth
    np.testing.assert_allclose(obs[0, 8:10], [0.0, -math.pi / 2], atol=1e-6)        # heading polar
    # SPEC 9: the reference's feature 4 duplicated feature 2.
    assert not np.allclose(obs[0, 2:4], obs[0, 6:8])


def test_observation_matches_float64_reference_on_random_states():
    env = envs.make("swarm")
    for seed in range(3):
        state, obs = env.reset(jax.random.PRNGKey(seed))
        ref = reference_observation(state.positions, state.headings, 7, 17.6)
        got = np.asarray(obs, np.float64)
        np.testing.assert_allclose(got[:, :7], ref[:, :7], rtol=1e-4)
        # Angle differences: compare modulo 2 pi where a wrap falls exactly on the boundary.
        diff = swarm.wrap_angle(jnp.asarray(got[:, 7:] - ref[:, 7:]))
        assert float(jnp.max(jnp.abs(diff))) < 1e-4
        assert not np.allclose(got[:, 7:14], got[:, 21:28])


def test_observe_is_a_pure_function_of_the_state():
    env = envs.make("swarm")
    state, obs = env.reset(jax.random.PRNGKey(0))
    np.testing.assert_array_equal(np.asarray(obs), np.asarray(env.observe(state)))
    # Perturbing one fish's heading changes only the observations that involve it.
    rotated = state.headings.at[0].set(swarm.apply_action(state.headings[:1], jnp.asarray([[0.5, 0.0]]))[0])
    obs2 = env.observe(state.replace(headings=rotated))
    assert not np.allclose(np.asarray(obs2[0]), np.asarray(obs[0]))


# ----------------------------------------------------------------------------- rewards, resets, determinism

def test_global_and_local_rewards():
    n = 12
    angle = np.linspace(0, 2 * np.pi, n, endpoint=False)
    positions = np.stack([np.cos(angle), np.sin(angle), np.zeros(n)], -1) * 4
    headings = np.stack([-np.sin(angle), np.cos(angle), np.zeros(n)], -1)
    s = state_of(positions, headings)
    glob = envs.make("swarm", num_fish=n, reward="global", episode_length=1000)
    np.testing.assert_allclose(np.asarray(glob.reward(s)), 1.0 / 1000, rtol=1e-5)
    local = envs.make("swarm", num_fish=n, reward="local")
    np.testing.assert_allclose(np.asarray(local.reward(s)), 1.0, atol=1e-5)
    flipped = s.replace(headings=s.headings.at[0].multiply(-1))
    assert float(local.reward(flipped)[0]) == pytest.approx(-1.0, abs=1e-4)


def test_reset_gives_every_fish_a_perceived_neighbour_in_the_ball():
    env = envs.make("swarm")
    states = jax.jit(jax.vmap(lambda k: env.reset(k)[0]))(jax.random.split(jax.random.PRNGKey(0), 50))
    assert env.init_radius == pytest.approx(25 ** (1 / 3) * 1.76, rel=1e-6)
    assert float(jnp.max(jnp.linalg.norm(states.positions, axis=-1))) <= env.init_radius + 1e-5
    seen = jax.vmap(lambda p, h: swarm.perceives_someone(p, h, env.zone))(states.positions, states.headings)
    assert bool(jnp.all(seen))
    np.testing.assert_allclose(np.linalg.norm(np.asarray(states.headings), axis=-1), 1.0, atol=1e-5)


def test_same_key_same_trajectory_and_truncation():
    env = envs.make("swarm", num_fish=8, episode_length=50)
    run = jax.jit(lambda k: swarm.rollout_expert(env, k))
    a, b = run(jax.random.PRNGKey(9)), run(jax.random.PRNGKey(9))
    for key in a:
        np.testing.assert_array_equal(np.asarray(a[key]), np.asarray(b[key]))
    c = run(jax.random.PRNGKey(10))
    assert not np.allclose(np.asarray(a["positions"]), np.asarray(c["positions"]))
    state, _ = env.reset(jax.random.PRNGKey(0))
    state = state.replace(t=jnp.int32(49))
    *_, terminated, truncated, _ = jax.jit(env.step)(state, jnp.zeros((8, 2)))
    assert bool(jnp.all(truncated)) and not bool(jnp.any(terminated))


def test_interface_and_bad_overrides():
    env = envs.make("swarm")
    assert (env.num_agents, env.obs_dim, env.act_dim, env.episode_length) == (25, 35, 2, 1000)
    assert env.action_high == pytest.approx(4 * DEG) and env.action_low == pytest.approx(-4 * DEG)
    assert hash(env) == hash(envs.make("swarm"))  # usable as a static jit argument
    with pytest.raises(ConfigError, match="env.speedd: unknown key"):
        envs.make("swarm", speedd=1.0)
    with pytest.raises(ConfigError, match="env.num_neighbours"):
        envs.make("swarm", num_fish=5)
    with pytest.raises(ConfigError, match="env.name: unknown environment 'fish'"):
        envs.make("fish")
    with pytest.raises(ConfigError, match="env.noise"):
        envs.make("swarm", noise="gaussian")


@pytest.mark.slow
def test_default_radii_mill_in_most_episodes():
    env = envs.make("swarm")
    keys = jax.random.split(jax.random.PRNGKey(2024), 20)
    time_avg = jax.jit(jax.vmap(lambda k: swarm.rollout_expert(env, k, record=False)["rotation"].mean()))(keys)
    assert int(jnp.sum(time_avg > 0.8)) >= 10


def test_von_mises_noise_statistics():
    x = np.asarray(swarm.sample_von_mises(jax.random.PRNGKey(0), 400.0, (200_000,)))
    assert abs(x.mean()) < 1e-3
    # Var of VM(kappa) = 1 - I1(kappa)/I0(kappa) ~= 1/kappa + 1/(2 kappa^2) for large kappa.
    assert x.std() == pytest.approx(math.sqrt(1 / 400 + 1 / (2 * 400 ** 2)), rel=0.01)
