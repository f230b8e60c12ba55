"""MJX Swimmer, Hopper and Walker2d against Gymnasium-v4's own CPU environments."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("mujoco.mjx")
pytest.importorskip("gymnasium")

import envs  # noqa: E402
from imarl_jax import referee  # noqa: E402

# Tolerances. MJX runs in float32 against Gymnasium's float64 MuJoCo, so the two trajectories
# start 1e-7 apart and the dynamics amplify it: measured worst errors over these 120 steps were
# 2e-6 (swimmer), 3e-5 (hopper) and 6e-5 (walker2d) in observation (relative to 1 + max |obs|)
# and up to 6e-5 in reward. 1e-3 leaves room for other CPUs' rounding while any wrong rule
# (frame skip, dt, a reward weight, the velocity clip, excluded coordinates) is off by far more:
# the x velocity alone is O(1) per step.
OBS_TOLERANCE = 1e-3
REWARD_TOLERANCE = 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("task", ["swimmer", "hopper", "walker2d"])
def test_parity_with_gymnasium_v4_for_120_steps(task):
    """Same qpos and qvel, same actions (in the full action box, so hopper and walker fall within
    the horizon and the termination rule is compared on both sides of it)."""
    result = referee.parity(envs.make(task), steps=120, seed=0, action_scale=1.0)
    assert result["obs"] < OBS_TOLERANCE, result
    assert result["reward"] < REWARD_TOLERANCE, result
    assert result["termination_mismatches"] == 0, result
    if task != "swimmer":  # the swimmer never terminates in v4
        assert result["first_termination"] is not None and result["first_termination"] < 100, result


def test_rk4_stage_loop_is_mujocos_rk4_step():
    """One RK4 frame of `rk4_step` (the default physics step) against MuJoCo's own float64
    `mj_step` from a state with 6 contacts. Measured: 2.5e-5 in qvel (float32 solver) and 2.5e-8
    in qpos; semi-implicit Euler instead of RK4 is 6e-2 off in qvel, and equal stage weights
    (1/4 each) miss qpos's 1e-6 at 4.9e-6."""
    import mujoco
    from mujoco import mjx
    from envs import mjx_locomotion
    assert all(mjx_locomotion.supports_stage_loop(envs.make(t).models[0]) for t in ("swimmer", "hopper", "walker2d"))
    env = envs.make("walker2d")
    model, mx = env.models
    rng = np.random.default_rng(0)
    qpos = model.qpos0 + rng.uniform(-0.05, 0.05, model.nq)
    qpos[1] -= 0.05  # feet into the floor: the contact solver runs
    qvel, ctrl = rng.uniform(-1, 1, model.nv), rng.uniform(-1, 1, model.nu)
    reference = mujoco.MjData(model)
    reference.qpos[:], reference.qvel[:], reference.ctrl[:] = qpos, qvel, ctrl
    mujoco.mj_step(model, reference)
    assert reference.ncon >= 4
    data = mjx.make_data(mx).replace(qpos=jnp.asarray(qpos, jnp.float32), qvel=jnp.asarray(qvel, jnp.float32),
                                     ctrl=jnp.asarray(ctrl, jnp.float32))
    ours = jax.jit(lambda d: mjx_locomotion.rk4_step(mx, d))(data)
    np.testing.assert_allclose(np.asarray(ours.qpos), reference.qpos, rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(ours.qvel), reference.qvel, rtol=0, atol=1e-4)
    assert float(ours.time) == pytest.approx(reference.time)


def test_interface_sizes_and_bounds_match_the_v4_spaces():
    gymnasium = pytest.importorskip("gymnasium")
    del gymnasium
    for task, (obs_dim, act_dim) in {"swimmer": (8, 2), "hopper": (11, 3), "walker2d": (17, 6)}.items():
        env = envs.make(task)
        reference = referee.make_gymnasium(referee.GYMNASIUM_IDS[task])
        assert (env.obs_dim, env.act_dim, env.num_agents) == (obs_dim, act_dim, 1)
        assert reference.observation_space.shape == (obs_dim,) and reference.action_space.shape == (act_dim,)
        assert env.action_low == float(reference.action_space.low.min())
        assert env.action_high == float(reference.action_space.high.max())
        assert env.episode_length == reference.spec.max_episode_steps == 1000
        assert env.dt == pytest.approx(reference.unwrapped.dt)


def test_solver_settings_are_options_and_validated():
    env = envs.make("hopper", solver_iterations=4, ls_iterations=2)
    assert (env.models[0].opt.iterations, env.models[0].opt.ls_iterations) == (4, 2)
    default = envs.make("hopper").models[0].opt  # measured choice (docs/RESULTS.md); the XML says 100 / 50
    assert (default.iterations, default.ls_iterations) == (16, 8)
    with pytest.raises(envs.ConfigError, match="env.solver_iterations"):
        envs.make("hopper", solver_iterations=0)
    with pytest.raises(envs.ConfigError, match="env.solver_iterations"):
        envs.make("hopper", solver_iterations="many")


def test_reset_noise_the_unhealthy_rule_and_the_velocity_clip():
    env = envs.make("hopper")
    state, obs = jax.jit(env.reset)(jax.random.PRNGKey(0))
    qpos0 = env.models[0].qpos0
    assert obs.shape == (1, 11) and state.data.qpos.shape == (6,)
    noise = np.asarray(state.data.qpos) - qpos0
    assert 0 < np.abs(noise).max() <= env.reset_noise_scale
    # Unhealthy: torso below 0.7 or tilted past 0.2 rad; any entry of qpos[2:], qvel beyond +-100.
    qpos, zero = jnp.asarray(qpos0, jnp.float32), jnp.zeros(6)
    healthy = jax.jit(jax.vmap(env.is_healthy))
    cases = [(qpos, zero), (qpos.at[1].set(0.69), zero), (qpos.at[2].set(0.21), zero), (qpos, zero.at[3].set(101.0))]
    assert healthy(*map(jnp.stack, zip(*cases))).tolist() == [True, False, False, False]
    # The velocity entries of the observation are clipped to +-10, as in v4 (the swimmer's are not).
    fast = state.replace(data=state.data.replace(qvel=zero.at[3].set(50.0)))
    assert float(env.observe(fast)[0, 5 + 3]) == 10.0


def test_checkpoints_hold_the_zero_size_arrays_of_mjx_data(tmp_path):
    """MJX data has zero-size fields (no activations, no contacts in the swimmer); orbax refuses
    them, so `checkpoint.save` stores stand-ins and restoring gives the original shapes back."""
    from imarl_jax import checkpoint
    tree = {"act": jnp.zeros((2, 0)), "qpos": jnp.arange(6.0).reshape(2, 3), "t": jnp.int32(7)}
    checkpoint.save(str(tmp_path), tree, step=5)
    back = checkpoint.restore_tree(str(tmp_path / "checkpoints" / "5"), jax.eval_shape(lambda: tree))
    assert back["act"].shape == (2, 0)
    np.testing.assert_array_equal(back["qpos"], tree["qpos"])
    assert int(back["t"]) == 7
