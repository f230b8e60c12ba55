"""Behaviour cloning (gcl.bc_steps): moments and sampling over valid steps only, and the fit itself."""

import jax
import jax.numpy as jnp
import numpy as np

from imarl_jax import bc, distributions, networks

LENGTHS = np.array([3, 10, 1], np.int32)


def demo_arrays(seed=0, d=4, a=2, t=10, n=2):
    """Episodes of LENGTHS valid steps; the steps beyond are 1e6 (they must never count)."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(len(LENGTHS), t, n, d)) * np.array([1.0, 3.0, 0.1, 0.0]) + np.array([0.5, -2.0, 7.0, 4.0])
    action = rng.uniform(-1, 1, size=(len(LENGTHS), t, n, a))
    for k, length in enumerate(LENGTHS):
        obs[k, length:] = 1e6
        action[k, length:] = 1e6
    return obs, action


def test_observation_moments_are_those_of_the_valid_steps_only():
    obs, _ = demo_arrays()
    mean, std = bc.observation_moments(jnp.asarray(obs, jnp.float32), jnp.asarray(LENGTHS))
    valid = np.concatenate([obs[k, :length].reshape(-1, obs.shape[-1]) for k, length in enumerate(LENGTHS)])
    np.testing.assert_allclose(mean, valid.mean(0), rtol=1e-5, atol=1e-5)  # float64 reference
    expected_std = valid.std(0)
    expected_std[expected_std < 1e-6] = 1.0  # the constant feature keeps its scale
    np.testing.assert_allclose(std, expected_std, rtol=1e-4, atol=1e-5)


def test_sampled_steps_are_uniform_over_the_valid_steps():
    draws = 140_000
    e, t, n = jax.jit(lambda k: bc.sample_steps(k, jnp.asarray(LENGTHS), 10, 2, draws))(jax.random.PRNGKey(0))
    e, t, n = map(np.asarray, (e, t, n))
    assert np.all(t < LENGTHS[e]) and set(np.unique(n)) == {0, 1}
    counts = np.zeros((len(LENGTHS), 10))
    np.add.at(counts, (e, t), 1)
    valid = np.arange(10)[None, :] < LENGTHS[:, None]
    expected = draws / valid.sum()  # 14 valid (episode, step) cells, 10,000 draws each
    assert np.all(counts[~valid] == 0)
    assert np.all(np.abs(counts[valid] - expected) < 5 * np.sqrt(expected)), counts


def fit(action_fn, fit_std, steps=600):
    """Clone a small clipped-normal policy onto actions `action_fn(obs)` of 3-D observations."""
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(4, 50, 2, 3)) * 2.0 + 1.0
    action = action_fn(obs, rng)
    net = networks.PolicyValue(act_dim=2, action_low=-1.0, action_high=1.0, initial_std=0.3, widths=(32, 32))
    params0 = net.init(jax.random.PRNGKey(0), jnp.zeros((1, 3)))
    length = jnp.full((4,), 50, jnp.int32)
    run = jax.jit(lambda p: bc.clone(net.apply, "clipped_normal", -1.0, 1.0, p, jnp.asarray(obs, jnp.float32),
                                     jnp.asarray(action, jnp.float32), length, jax.random.PRNGKey(2), steps, 128,
                                     1e-2, fit_std=fit_std))
    params, (mean, std), loss = run(params0)
    _, mu, sigma = net.apply(params, (jnp.asarray(obs, jnp.float32) - mean) / std)
    return obs, action, np.asarray(distributions.mode("clipped_normal", mu, -1.0, 1.0)), np.asarray(sigma), float(loss)


W = np.array([[0.4, -0.2], [0.1, 0.3], [-0.3, 0.2]])


def test_clone_fits_the_demonstrated_mean_and_leaves_the_exploration_std():
    obs, action, mode, sigma, loss = fit(lambda o, rng: np.clip(o @ W + 0.1, -1, 1), fit_std=False)
    mse = np.mean((mode - action) ** 2)
    assert mse < 0.02 * np.var(action) and abs(loss - mse) < 0.01, (mse, np.var(action), loss)
    # The std head is not fitted: the policy explores around the cloned mean with ~vracer.initial_std.
    np.testing.assert_allclose(sigma, 0.3, rtol=0.1)


def test_clone_with_fit_std_recovers_the_demonstrations_noise():
    noise = 0.1
    obs, action, mode, sigma, _ = fit(lambda o, rng: np.clip(o @ W + 0.1 + noise * rng.normal(size=o.shape[:3] + (2,)),
                                                             -1, 1), fit_std=True, steps=1200)
    assert np.mean((mode - np.clip(obs @ W + 0.1, -1, 1)) ** 2) < 0.1 * noise ** 2 + 0.002
    assert 0.7 * noise < np.median(sigma) < 1.4 * noise, np.median(sigma)
