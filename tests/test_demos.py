"""Demonstration files: generation, round trip and rejection of bad files; CMA-ES objective."""

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import swarm
from imarl_jax import demos

SMALL = {"num_fish": 6, "num_neighbours": 3, "episode_length": 40}


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("demos") / "small.npz")
    demos.make_swarm_demos(path, num=3, min_rotation=0.0, seed=0, env_options=SMALL, batch=4, progress=False)
    return path


def test_round_trip(demo_file):
    d = demos.load(demo_file, env_name="swarm", obs_dim=15, act_dim=2, num_agents=6)
    assert d.obs.shape == (3, 40, 6, 15) and d.obs.dtype == np.float32
    assert d.actions.shape == (3, 40, 6, 2) and d.rewards.shape == (3, 40, 6)
    assert d.extras["positions"].shape == (3, 40, 6, 3) and d.extras["rotation"].shape == (3, 40)
    assert d.meta["env"]["name"] == "swarm" and d.meta["env"]["num_fish"] == 6
    assert 0 < d.meta["acceptance_rate"] <= 1 and len(d.meta["candidate_seeds"]) == 3
    # Index t describes s_t: obs[t] is the observation of positions[t], headings[t].
    env = envs.make("swarm", **SMALL)
    s = swarm.SwarmState(jnp.asarray(d.extras["positions"][1, 7]), jnp.asarray(d.extras["headings"][1, 7]), jnp.int32(7))
    np.testing.assert_allclose(np.asarray(env.observe(s)), d.obs[1, 7], atol=1e-5)
    # The recorded action moves s_t to s_{t+1} (where not clipped at the box).
    nxt = env.step(s, jnp.asarray(d.actions[1, 7]))[0]
    inside = np.all(np.abs(d.actions[1, 7]) < env.action_high - 1e-7, axis=-1)
    np.testing.assert_allclose(np.asarray(nxt.headings)[inside], d.extras["headings"][1, 8][inside], atol=1e-5)
    # Rotation recorded per step equals the order parameter of that state.
    np.testing.assert_allclose(d.extras["rotation"][1, 7], float(swarm.rotation(s.positions, s.headings)), atol=1e-6)


def test_summary_averages_order_and_geometry_from_a_step_on(demo_file, capsys):
    """`demos summary`: per-episode means over steps >= from_step, then over episodes, against
    float64 NumPy from the recorded positions and headings (and the recorded rotation)."""
    d = demos.load(demo_file)
    out = demos.swarm_summary(d, from_step=10)
    pos = d.extras["positions"][:, 10:].astype(np.float64)
    centred = pos - pos.mean(axis=2, keepdims=True)
    radius = np.linalg.norm(centred, axis=-1).mean(-1).mean(-1)
    dist = np.linalg.norm(pos[..., None, :, :] - pos[..., :, None, :], axis=-1)
    dist[..., np.arange(6), np.arange(6)] = np.inf
    spacing = dist.min(-1).mean(-1).mean(-1)
    assert out["episodes"] == 3 and out["from_step"] == 10
    assert out["school_radius"] == pytest.approx(radius.mean(), rel=1e-3)
    assert out["school_radius_std"] == pytest.approx(radius.std(), rel=1e-2, abs=1e-4)
    assert out["nearest_distance"] == pytest.approx(spacing.mean(), rel=1e-3)
    assert out["rotation"] == pytest.approx(d.extras["rotation"][:, 10:].mean(-1).mean(), abs=1e-4)
    bound = np.deg2rad(4.0)  # the demos' env.max_turn_deg
    at_bound = (np.abs(d.actions[:, 10:].astype(np.float64)) >= bound * (1 - 1e-4)).mean(axis=(2, 3)).mean(-1)
    assert 0 < out["action_at_bound"] == pytest.approx(at_bound.mean(), abs=1e-4)
    demos.main(["summary", demo_file, demo_file, "--from-step", "10"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 and '"school_radius"' in lines[0]
    with pytest.raises(demos.ConfigError, match="--from-step"):
        demos.swarm_summary(d, from_step=40)


def test_acceptance_threshold_is_applied(tmp_path):
    path = str(tmp_path / "milling.npz")
    demos.make_swarm_demos(path, num=2, min_rotation=0.5, seed=1, env_options={"episode_length": 300},
                           batch=8, progress=False)
    d = demos.load(path, env_name="swarm")
    assert np.all(d.extras["rotation"].mean(axis=1) > 0.5)
    assert d.meta["time_averaged_rotation"] == pytest.approx(d.extras["rotation"].mean(axis=1).tolist(), abs=1e-6)


def _rewrite(src, dst, **changes):
    with np.load(src) as f:
        data = {k: f[k] for k in f.files}
    data.update(changes)
    np.savez(dst, **data)
    return dst


def test_bad_files_are_rejected_clearly(demo_file, tmp_path):
    with pytest.raises(demos.DemoFileError, match="missing.npz: demonstration file not found"):
        demos.load(str(tmp_path / "missing.npz"))
    with open(demo_file, "rb") as f:
        blob = f.read()
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(demos.DemoFileError, match="truncated.npz: not a readable"):
        demos.load(str(truncated))
    with np.load(demo_file) as f:
        obs = f["obs"].copy()
    obs[0, 3, 2, 1] = np.nan
    with pytest.raises(demos.DemoFileError, match="nan.npz: obs contains NaN"):
        demos.load(_rewrite(demo_file, str(tmp_path / "nan.npz"), obs=obs))
    with pytest.raises(demos.DemoFileError, match=r"shape.npz: actions has shape \[3, 40, 6, 3\]"):
        demos.load(_rewrite(demo_file, str(tmp_path / "shape.npz"), actions=np.zeros((3, 40, 6, 3), np.float32)))
    with pytest.raises(demos.DemoFileError, match="dtype.npz: rewards has dtype float64"):
        demos.load(_rewrite(demo_file, str(tmp_path / "dtype.npz"), rewards=np.zeros((3, 40, 6))))
    with pytest.raises(demos.DemoFileError, match="made for environment 'swarm', not 'hopper'"):
        demos.load(demo_file, env_name="hopper")
    with pytest.raises(demos.DemoFileError, match="obs has shape"):
        demos.load(demo_file, obs_dim=35)
    with pytest.raises(demos.DemoFileError, match="meta is not valid JSON"):
        demos.load(_rewrite(demo_file, str(tmp_path / "meta.npz"), meta=np.array("{oops")))


def test_cli_rejects_bad_input_with_exit_code_2(tmp_path):
    for args in (["swarm", "--set", "env.radius=1"], ["swarm", "--num", "0"], ["swarm", "--min-rotation", "1.5"],
                 ["swarm", "--set", "train.seed=1"], ["random", "--num", "0"]):
        proc = subprocess.run([sys.executable, "-m", "imarl_jax.demos", *args, "--out", str(tmp_path / "x.npz")],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1 and proc.stderr.startswith("error: ")
        assert "Traceback" not in proc.stderr


def test_random_episodes_are_uniform_turns_in_the_demo_format(demo_file, tmp_path, capsys):
    """`demos random`: counter-examples for gcl.negatives. Each recorded action is inside the box,
    moves s_t to s_{t+1} through the environment's step, and the turns are spread over the box."""
    out = str(tmp_path / "random.npz")
    demos.main(["random", "--num", "3", "--seed", "1", "--out", out,
                *[f"--set=env.{k}={v}" for k, v in SMALL.items()]])
    printed = json.loads(capsys.readouterr().out)
    d = demos.load(out, env_name="swarm", obs_dim=15, act_dim=2, num_agents=6)
    assert printed["episodes"] == 3 and d.meta["policy"].startswith("uniform random")
    env = envs.make("swarm", **SMALL)
    assert np.all(np.abs(d.actions) <= env.action_high)
    # Uniform on [-a, a]: mean |action| is a / 2, not piled on the bound as the zone model's can be.
    np.testing.assert_allclose(np.abs(d.actions).mean(), env.action_high / 2, rtol=0.05)
    for t in (0, 17):
        s = swarm.SwarmState(jnp.asarray(d.extras["positions"][2, t]), jnp.asarray(d.extras["headings"][2, t]),
                             jnp.int32(t))
        np.testing.assert_allclose(np.asarray(env.observe(s)), d.obs[2, t], atol=1e-5)
        nxt, _, reward, *_ = env.step(s, jnp.asarray(d.actions[2, t]))
        np.testing.assert_allclose(np.asarray(nxt.headings), d.extras["headings"][2, t + 1], atol=1e-5)
        np.testing.assert_allclose(np.asarray(reward), d.rewards[2, t], atol=1e-6)
    assert not np.allclose(d.actions[0], d.actions[1])  # episodes draw their own turns

    # `demos merge`: the episodes of both files in order, each source's meta kept.
    merged = str(tmp_path / "merged.npz")
    demos.main(["merge", demo_file, out, "--out", merged])
    m, z = demos.load(merged, env_name="swarm"), demos.load(demo_file)
    assert m.num_episodes == 6 and [p["episodes"] for p in m.meta["merged_from"]] == [3, 3]
    np.testing.assert_array_equal(m.obs[:3], z.obs)
    np.testing.assert_array_equal(m.extras["headings"][3:], d.extras["headings"])
    np.testing.assert_array_equal(m.lengths, np.full(6, 40))
    other = str(tmp_path / "longer.npz")
    demos.main(["random", "--num", "1", "--out", other, *[f"--set=env.{k}={v}" for k, v in SMALL.items()],
                "--set=env.episode_length=50"])
    with pytest.raises(demos.DemoFileError, match="longer.npz: episodes of shape"):
        demos.merge([demo_file, other], str(tmp_path / "bad.npz"))


def test_cmaes_objective_averages_the_whole_episode():
    # SPEC 9: the reference averaged only the initial rotation.
    env = envs.make("swarm", num_fish=10, episode_length=120)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    radii = jnp.asarray([0.6, 2.0, 15.0])
    value = float(jax.jit(lambda r: demos.mean_rotation(env, r, keys))(radii))
    per_step = jax.jit(jax.vmap(lambda k: swarm.rollout_expert(env, k, record=False)["rotation"]))(keys)
    assert value == pytest.approx(float(per_step.mean()), rel=1e-5)
    assert value != pytest.approx(float(per_step[:, 0].mean()), rel=1e-2)
    # The k-nearest analysis variant: all N - 1 neighbours is the model itself, fewer is not.
    restricted = jax.jit(lambda r, k: demos.mean_rotation(env, r, keys, nearest=k), static_argnums=1)
    assert float(restricted(radii, 9)) == pytest.approx(value, rel=1e-6)
    assert float(restricted(radii, 2)) != pytest.approx(value, rel=1e-3)


def test_cmaes_tuning_improves_rotation_and_is_recorded(tmp_path):
    path = str(tmp_path / "tuned.npz")
    demos.make_swarm_demos(path, num=1, min_rotation=0.0, seed=0, tune=True, generations=3,
                           env_options={"num_fish": 8, "episode_length": 100}, batch=2, progress=False)
    d = demos.load(path, env_name="swarm")
    hist = d.meta["cma_es"]["history"]
    assert len(hist) == 3 and all(0 <= h["best"] <= 1 for h in hist)
    radii = d.meta["cma_es"]["radii"]
    assert 0.6 <= radii[0] <= 2.0 and 0 <= radii[1] <= 20 and 0 <= radii[2] <= 20
    assert d.meta["env"]["repulsion_radius"] == pytest.approx(radii[0], rel=1e-6)
    assert d.meta["radii"]["attraction"] == pytest.approx(sum(radii), rel=1e-5)


def test_scale_packs_each_school_about_its_centre_and_recomputes_the_observations(demo_file, tmp_path, capsys):
    """`demos scale`: positions scaled about each step's centre (float64 NumPy), the observations
    those of the scaled states, headings, actions and the scale-free order parameters unchanged;
    scale 1 gives back the file's own observations."""
    d = demos.load(demo_file)
    env = envs.make("swarm", **SMALL)
    same = demos.load(demos.scale_swarm(demo_file, str(tmp_path / "one.npz"), 1.0))
    np.testing.assert_allclose(same.obs, d.obs, atol=1e-5)
    out = str(tmp_path / "packed.npz")
    demos.main(["scale", demo_file, "--scale", "0.5", "--out", out])
    printed = json.loads(capsys.readouterr().out)
    packed = demos.load(out, env_name="swarm", obs_dim=15, act_dim=2, num_agents=6)
    pos = d.extras["positions"].astype(np.float64)
    centre = pos.mean(axis=2, keepdims=True)
    np.testing.assert_allclose(packed.extras["positions"], centre + 0.5 * (pos - centre), atol=1e-4)
    for key in ("headings", "rotation", "polarization"):
        np.testing.assert_array_equal(packed.extras[key], d.extras[key])
    np.testing.assert_array_equal(packed.actions, d.actions)
    s = swarm.SwarmState(jnp.asarray(packed.extras["positions"][2, 9]), jnp.asarray(packed.extras["headings"][2, 9]),
                         jnp.int32(9))
    np.testing.assert_allclose(np.asarray(env.observe(s)), packed.obs[2, 9], atol=1e-5)
    np.testing.assert_allclose(float(swarm.rotation(s.positions, s.headings)), d.extras["rotation"][2, 9], atol=1e-5)
    full = demos.swarm_summary(d)
    assert printed["school_radius"] == pytest.approx(0.5 * full["school_radius"], rel=1e-3)
    assert printed["nearest_distance"] == pytest.approx(0.5 * full["nearest_distance"], rel=1e-3)
    assert packed.meta["scaled_from"]["scale"] == 0.5
    bad = subprocess.run([sys.executable, "-m", "imarl_jax.demos", "scale", demo_file, "--scale", "0",
                          "--out", str(tmp_path / "bad.npz")], capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.strip().count("\n") == 0 and "--scale" in bad.stderr
