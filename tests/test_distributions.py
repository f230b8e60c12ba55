"""Action distributions against float64 NumPy/SciPy references."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest
from scipy import integrate, stats

from imarl_jax import distributions as dist

LOW, HIGH = -0.07, 0.07


def test_clipped_normal_log_prob_inside_and_on_bounds():
    mean = np.array([[0.01, -0.05], [0.06, 0.0]])
    std = np.array([[0.02, 0.03], [0.01, 0.05]])
    action = np.array([[0.02, LOW], [HIGH, 0.069]])
    got = np.asarray(dist.log_prob("clipped_normal", jnp.asarray(action, jnp.float32), jnp.asarray(mean, jnp.float32),
                                   jnp.asarray(std, jnp.float32), LOW, HIGH))
    ref = np.zeros(2)
    for i in range(2):
        for j in range(2):
            a, m, s = action[i, j], mean[i, j], std[i, j]
            if a <= LOW:
                ref[i] += stats.norm.logcdf(LOW, m, s)
            elif a >= HIGH:
                ref[i] += stats.norm.logsf(HIGH, m, s)
            else:
                ref[i] += stats.norm.logpdf(a, m, s)
    np.testing.assert_allclose(got, ref, rtol=1e-5)


def test_clipped_normal_far_tail_mass_is_finite():
    # A mean far outside the box: the bound carries almost all mass and the opposite bound a tiny
    # one; log space keeps both finite.
    lp = dist.log_prob("clipped_normal", jnp.asarray([[LOW], [HIGH]]), jnp.asarray([[1.0], [1.0]]),
                       jnp.asarray([[0.01], [0.01]]), LOW, HIGH)
    assert np.all(np.isfinite(np.asarray(lp)))
    assert float(lp[1]) == pytest.approx(0.0, abs=1e-6)
    assert float(lp[0]) < -1000


def _clipped_kl_reference(m1, s1, m2, s2, low, high):
    p, q = stats.norm(m1, s1), stats.norm(m2, s2)
    inside = integrate.quad(lambda x: p.pdf(x) * (p.logpdf(x) - q.logpdf(x)), low, high, epsabs=1e-13, epsrel=1e-11)[0]
    lo = p.cdf(low) * (p.logcdf(low) - q.logcdf(low))
    hi = p.sf(high) * (p.logsf(high) - q.logsf(high))
    return inside + lo + hi


@pytest.mark.parametrize("m1,s1,m2,s2", [
    (0.0, 0.035, 0.01, 0.03), (0.06, 0.02, -0.02, 0.05), (-0.08, 0.01, 0.0, 0.035), (0.01, 0.1, 0.02, 0.09)])
def test_clipped_normal_kl_matches_quadrature(m1, s1, m2, s2):
    got = float(dist.kl("clipped_normal", *(jnp.asarray([v], jnp.float32) for v in (m1, s1, m2, s2)), LOW, HIGH))
    ref = _clipped_kl_reference(m1, s1, m2, s2, LOW, HIGH)
    assert got == pytest.approx(ref, rel=2e-3, abs=1e-6)


def test_clipped_normal_kl_is_zero_for_equal_and_has_a_gradient():
    f = lambda m2: dist.kl("clipped_normal", jnp.asarray([0.01]), jnp.asarray([0.03]), m2, jnp.asarray([0.03]), LOW, HIGH)  # noqa: E731
    assert float(f(jnp.asarray([0.01]))) == pytest.approx(0.0, abs=1e-6)
    g = jax.grad(lambda m: f(m).sum())(jnp.asarray([0.02]))
    eps = 1e-4
    fd = (float(f(jnp.asarray([0.02 + eps]))[()]) - float(f(jnp.asarray([0.02 - eps]))[()])) / (2 * eps)
    assert float(g[0]) == pytest.approx(fd, rel=1e-2)


def test_normal_kl_and_log_prob():
    m1, s1, m2, s2 = 0.3, 0.5, -0.1, 0.8
    got = float(dist.kl("normal", *(jnp.asarray([v]) for v in (m1, s1, m2, s2)), LOW, HIGH))
    ref = np.log(s2 / s1) + (s1 ** 2 + (m1 - m2) ** 2) / (2 * s2 ** 2) - 0.5
    assert got == pytest.approx(ref, rel=1e-5)
    lp = float(dist.log_prob("normal", jnp.asarray([0.2]), jnp.asarray([m1]), jnp.asarray([s1]), LOW, HIGH))
    assert lp == pytest.approx(stats.norm.logpdf(0.2, m1, s1), rel=1e-5)


def test_squashed_normal_density_integrates_to_one_and_samples_in_box():
    m, s = 0.3, 0.7
    f = lambda a: float(np.exp(dist.log_prob("squashed_normal", jnp.asarray([a], jnp.float32), jnp.asarray([m]), jnp.asarray([s]), -2.0, 3.0)))  # noqa: E731
    # The integrand is float32: ask quad for what float32 can give (its default 1.5e-8 warns of roundoff).
    total = integrate.quad(f, -2.0 + 1e-7, 3.0 - 1e-7, limit=200, epsabs=1e-6, epsrel=1e-6)[0]
    assert total == pytest.approx(1.0, abs=2e-3)
    x = dist.sample("squashed_normal", jax.random.PRNGKey(0), jnp.full((1000, 1), 5.0), jnp.ones((1000, 1)), -2.0, 3.0)
    assert float(x.min()) >= -2.0 and float(x.max()) <= 3.0


def test_clipped_samples_hit_the_bounds_with_the_tail_mass():
    x = np.asarray(dist.sample("clipped_normal", jax.random.PRNGKey(1), jnp.full((200_000, 1), 0.05),
                               jnp.full((200_000, 1), 0.03), LOW, HIGH))
    assert x.min() >= LOW and x.max() <= HIGH
    assert np.mean(x == HIGH) == pytest.approx(stats.norm.sf(HIGH, 0.05, 0.03), abs=3e-3)
    assert float(dist.mode("clipped_normal", jnp.asarray([0.5]), LOW, HIGH)[0]) == pytest.approx(HIGH)
