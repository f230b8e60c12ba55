"""IMARL end to end on a tiny swarm: GCL inside the training scan, its invariants, reward transfer."""

import dataclasses
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from imarl_jax import (checkpoint, config as cfg, demos as demos_lib, evaluate, gcl, replay as replay_lib,
                       reward as reward_lib, runner, train)

TINY_IRL = ["env.num_fish=4", "env.num_neighbours=2", "env.episode_length=10", "train.num_envs=2",
            "train.total_steps=240", "train.log_every=40", "train.checkpoint_every=120", "train.progress=false",
            "replay.capacity=80", "replay.start_size=40", "replay.refresh_every=5", "vracer.batch_size=4",
            "networks.policy_width=8", "networks.reward_width=16", "gcl.enabled=true", "gcl.demo_episodes=6",
            "gcl.demo_min_rotation=0.0", "gcl.reward_every=2", "gcl.learning_rate=0.01", "gcl.background_size=12",
            "gcl.demo_batch=4", "gcl.background_batch=4", "gcl.weight_temperature=10",
            "networks.folded_bias=false"]  # the plain network, as every run saved before session 54 (the
# forward-RL tests run the default folded one); the fold and the old runs' config are tested below


@pytest.fixture(scope="module")
def irl_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("irl")
    config = cfg.from_dict(cfg.apply_overrides({}, [*TINY_IRL, f"gcl.demos={root / 'demos.npz'}"]))
    summary = runner.run(config, str(root / "run"), num_seeds=2, progress=False, echo=lambda *a: None)
    return config, str(root / "run"), summary


def test_irl_run_logs_reward_metrics_and_exports(irl_run):
    config, run_dir, summary = irl_run
    assert os.path.exists(config.gcl.demos)  # generated because it was missing
    rows = [json.loads(line) for line in open(os.path.join(run_dir, "metrics.jsonl"))]
    last = [r for r in rows if r["env_steps"] == 240]
    assert len(last) == 2
    for r in last:
        for key in ("demo_return", "background_return", "log_z", "ess", "reward_updates", "episode_return",
                    "learned_return"):
            assert r[key] is not None and np.isfinite(r[key]), key
        assert r["reward_updates"] == 100  # after every learning iteration, 20 (learning_starts) to 119
        assert 1.0 <= r["ess"] <= 8.0
        assert 0.0 <= r["background_share"] <= 1.0
    export = checkpoint.load_export(run_dir)
    assert export["meta"]["seeds"] == [0, 1]
    assert "reward_params" in export and "controller" in export


def test_replay_rewards_are_current_for_every_agent(irl_run):
    """After reward updates all agents' replay rewards come from the current reward network (the
    reference refreshed only agent 0's)."""
    config, run_dir, _ = irl_run
    _, state, _ = checkpoint.restore(run_dir)
    trainer = train.make_train(config)
    for seed in range(2):
        s = jax.tree_util.tree_map(lambda x: x[seed], state)
        expected = trainer.reward_fn(s.gcl.params, s.replay.obs, s.replay.action)
        np.testing.assert_allclose(s.replay.reward, expected, rtol=1e-5, atol=1e-6)
        assert float(jnp.std(s.replay.reward[..., -1])) > 0  # the last agent's rewards are learned ones too


def test_demonstrations_are_rescaled_like_replay(irl_run):
    """The controller and the cache see demonstrations through the replay's scaler."""
    config, run_dir, _ = irl_run
    _, state, _ = checkpoint.restore(run_dir)
    trainer = train.make_train(config)
    s = jax.tree_util.tree_map(lambda x: x[0], state)
    assert bool(s.scaler.fitted)
    demos = trainer.demo_data()
    scaled = (demos.obs - s.scaler.mean) / s.scaler.std
    d, a = scaled.shape[-1], demos.action.shape[-1]
    expected = gcl.fit_controller(scaled.reshape(-1, d), demos.action.reshape(-1, a), jnp.ones(scaled.size // d, bool))
    np.testing.assert_allclose(s.gcl.controller.weights, expected.weights, rtol=1e-4, atol=1e-4)
    row = gcl.demo_columns(gcl.controller_log_prob(expected, "clipped_normal", trainer.policy.low, trainer.policy.high),
                           demos, s.scaler.apply)
    np.testing.assert_allclose(s.gcl.log_q[0, :row.shape[0]], row, rtol=1e-4, atol=1e-3)


def test_learned_reward_ranks_demonstrations_above_random_trajectories(irl_run):
    config, run_dir, _ = irl_run
    demos = demos_lib.load(config.gcl.demos)
    env = config.env.make()

    def random_episode(key):
        def body(state, k):
            k_a, k_s = jax.random.split(k)
            action = jax.random.uniform(k_a, (env.num_agents, env.act_dim), minval=env.action_low, maxval=env.action_high)
            obs = env.observe(state)
            state, *_ = env.step(state, action, k_s)
            return state, (obs, action)
        state, _ = env.reset(key)
        return jax.lax.scan(body, state, jax.random.split(key, env.episode_length))[1]

    obs, actions = jax.vmap(random_episode)(jax.random.split(jax.random.PRNGKey(7), 6))
    for seed in range(2):
        model = reward_lib.load(run_dir, seed=seed)
        demo_return = np.asarray(model.returns(demos.obs, demos.actions)).mean()
        random_return = np.asarray(model.returns(obs, actions)).mean()
        assert demo_return > random_return, (seed, demo_return, random_return)


def test_reward_cli_reports_returns(irl_run, capsys, tmp_path):
    config, run_dir, _ = irl_run
    reward_lib.main(["--run", run_dir, "--demos", config.gcl.demos])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["episodes"] == 6 and len(out["return_per_agent"]) == 2
    # Several files: one line each, in order, under the same reward (here the first 3 episodes).
    data = np.load(config.gcl.demos)
    half = str(tmp_path / "half.npz")
    np.savez(half, **{k: data[k] if data[k].ndim == 0 else data[k][:3] for k in data.files})
    reward_lib.main(["--run", run_dir, "--seed", "1", "--demos", config.gcl.demos, half])
    lines = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()[-2:]]
    assert [line["demos"] for line in lines] == [config.gcl.demos, half]
    assert lines[0]["return_per_agent"] == out["return_per_agent"][1:]
    model = reward_lib.load(run_dir, seed=1)
    expected = np.asarray(model.returns(data["obs"][:3], data["actions"][:3])).mean()
    np.testing.assert_allclose(lines[1]["return_per_agent"][0], expected, rtol=1e-5)
    # --gamma: the discounted return from t = 0 against a float64 NumPy sum, on episodes cut short.
    cut = str(tmp_path / "cut.npz")
    np.savez(cut, **{k: data[k] for k in data.files if k != "lengths"}, lengths=np.array([3, 7, 1, 5, 2, 4]))
    reward_lib.main(["--run", run_dir, "--seed", "0", "--gamma", "0.9", "--demos", cut])
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    per_step = np.asarray(reward_lib.load(run_dir, seed=0)(data["obs"], data["actions"]), np.float64)  # [K, T, N]
    lengths = np.array([3, 7, 1, 5, 2, 4])
    valid = np.arange(per_step.shape[1])[None, :, None] < lengths[:, None, None]
    discounted = np.sum(np.where(valid, per_step * 0.9 ** np.arange(per_step.shape[1])[None, :, None], 0.0), axis=1)
    np.testing.assert_allclose(line["discounted_return_per_agent"][0], discounted.mean(), rtol=1e-5)
    np.testing.assert_allclose(line["reward_per_step"][0], per_step[np.broadcast_to(valid, per_step.shape)].mean(),
                               rtol=1e-5)
    assert line["mean_length"] == lengths.mean()
    # --ablate mean: feature d is replaced by its mean over the valid steps only (the cut lengths),
    # every other feature and the lengths left alone.
    reward_lib.main(["--run", run_dir, "--seed", "0", "--ablate", "mean", "--demos", cut])
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rows = line["ablation"][0]
    assert line["ablation_mode"] == "mean" and [r["feature"] for r in rows] == [f"obs[{d}]" for d in
                                                                                 range(data["obs"].shape[-1])]
    model = reward_lib.load(run_dir, seed=0)
    base = float(np.asarray(model.returns(data["obs"], data["actions"], lengths)).mean())
    for d in (0, data["obs"].shape[-1] - 1):
        mean = np.asarray(data["obs"], np.float64)[..., d][np.broadcast_to(valid, per_step.shape)].mean()
        copy = np.array(data["obs"])
        copy[..., d] = mean
        expected = float(np.asarray(model.returns(copy, data["actions"], lengths)).mean())
        assert rows[d]["value"] == pytest.approx(mean, rel=1e-5)
        assert rows[d]["return"] == pytest.approx(expected, rel=1e-5, abs=1e-6)
        assert rows[d]["change"] == pytest.approx(expected - base, rel=1e-4, abs=1e-6)
    assert any(abs(r["change"]) > 1e-6 for r in rows)   # the reward uses its inputs
    with pytest.raises(SystemExit) as exit_info:
        reward_lib.main(["--run", run_dir, "--gamma", "1.5", "--demos", cut])
    assert exit_info.value.code == 2 and "--gamma" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:   # --out takes one file
        reward_lib.main(["--run", run_dir, "--demos", config.gcl.demos, half, "--out", str(tmp_path / "r.npz")])
    assert exit_info.value.code == 2 and "--out" in capsys.readouterr().err


def test_frozen_reward_transfer_trains_on_the_learned_reward(irl_run, tmp_path, capsys):
    config, run_dir, _ = irl_run
    base = [o for o in TINY_IRL if not o.startswith("gcl.")] + ["train.total_steps=80", "train.checkpoint_every=80"]
    transfer = cfg.from_dict(cfg.apply_overrides({}, [*base, f"reward.from={run_dir}", "reward.seed=1"]))
    runner.run(transfer, str(tmp_path / "transfer"), num_seeds=1, progress=False)
    _, state, _ = checkpoint.restore(str(tmp_path / "transfer"))
    s = jax.tree_util.tree_map(lambda x: x[0], state)
    model = reward_lib.load(run_dir, seed=1)
    raw = s.replay.obs * s.scaler.std + s.scaler.mean
    np.testing.assert_allclose(s.replay.reward, model(raw, s.replay.action), rtol=1e-4, atol=1e-5)
    # Training logs the policy's return under that reward: per interval (40 steps = 20 iterations,
    # 2 episodes of 10 per environment), the mean over episodes of the agent-averaged sum of what
    # replay holds (all 40 iterations; a frozen reward is never refreshed).
    rows = [json.loads(line) for line in open(tmp_path / "transfer" / "metrics.jsonl")]
    per_episode = np.asarray(s.replay.reward, np.float64).reshape(4, 10, 2, -1).sum(axis=1).mean(axis=-1)
    assert [r["env_steps"] for r in rows] == [40, 80]
    for r, episodes in zip(rows, (per_episode[:2], per_episode[2:])):
        assert r["learned_return"] == pytest.approx(float(episodes.mean()), rel=1e-5, abs=1e-5)
    # The config names the source and the transfer reads what it trained on from the export.
    assert transfer.reward.from_run == run_dir
    # Its evaluation scores the rollouts under that frozen reward (seed 1's), as a brute force does.
    report = evaluate.evaluate_run(str(tmp_path / "transfer"), episodes=2)
    trainer, params, scaler, _, _ = evaluate.load_policy(str(tmp_path / "transfer"))
    traj = evaluate.rollout_policy(trainer, params, scaler, jax.random.PRNGKey(12345), 2, record=True)
    expected = np.asarray(model.returns(traj["obs"], traj["action"])).mean(axis=-1)
    np.testing.assert_allclose(report["learned_returns"], expected, rtol=1e-5, atol=1e-5)
    # A copy whose reward source is not on this machine still evaluates, without the learned return.
    moved = tmp_path / "moved"
    shutil.copytree(tmp_path / "transfer", moved, ignore=shutil.ignore_patterns("checkpoints"))
    text = (moved / "config.yaml").read_text()
    (moved / "config.yaml").write_text(text.replace(f"from: {run_dir}", f"from: {tmp_path / 'gone'}"))
    again = evaluate.evaluate_run(str(moved), episodes=2)
    assert "learned_return_mean" not in again and again["returns"] == report["returns"]
    assert "not here" in capsys.readouterr().err


def test_evaluate_scores_an_irl_policy_under_its_own_seed_reward(irl_run, capsys):
    """`learned_return_mean`: each seed's rollouts under that seed's learned reward (not another
    seed's), equal to the reward CLI's per-agent return of the same episodes."""
    _, run_dir, _ = irl_run
    both = evaluate.evaluate_seeds(run_dir, [1, 0], episodes=2)
    for report, i in zip(both, [1, 0]):
        trainer, params, scaler, _, _ = evaluate.load_policy(run_dir, i)
        traj = evaluate.rollout_policy(trainer, params, scaler, jax.random.PRNGKey(12345), 2, record=True)
        model = reward_lib.load(run_dir, seed=i)
        expected = np.asarray(model.returns(traj["obs"], traj["action"])).mean(axis=-1)
        np.testing.assert_allclose(report["learned_returns"], expected, rtol=1e-5, atol=1e-5)
        assert report["learned_return_mean"] == pytest.approx(float(expected.mean()), rel=1e-5, abs=1e-5)
    other = reward_lib.load(run_dir, seed=0)
    traj = evaluate.rollout_policy(*evaluate.load_policy(run_dir, 1)[:3], jax.random.PRNGKey(12345), 2, record=True)
    assert not np.allclose(both[0]["learned_returns"], np.asarray(other.returns(traj["obs"], traj["action"])).mean(-1))


def test_freeze_after_stops_the_reward_and_the_policy_trains_on(irl_run, tmp_path):
    """gcl.freeze_after: the reward updates at the unfrozen run's steps up to the freeze, then
    keeps its parameters while the policy goes on learning against them. Not bitwise against the
    unfrozen run: the two are different programs, and under the suite's XLA flags their summation
    orders may differ by an ulp (the scaler's moments, session 50), which 20 reward updates of
    this tiny run amplify."""
    config, run_dir, _ = irl_run
    assert 120 in checkpoint.steps(run_dir)
    frozen = cfg.from_dict(cfg.apply_overrides({}, [*TINY_IRL, f"gcl.demos={config.gcl.demos}", "gcl.freeze_after=120"]))
    runner.run(frozen, str(tmp_path / "run"), num_seeds=2, progress=False, echo=lambda *a: None)
    _, at_freeze, _ = checkpoint.restore(str(tmp_path / "run"), step=120)
    _, unfrozen, _ = checkpoint.restore(run_dir, step=120)
    _, end, _ = checkpoint.restore(str(tmp_path / "run"))
    for a, b in zip(jax.tree_util.tree_leaves(at_freeze.gcl.params), jax.tree_util.tree_leaves(end.gcl.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(end.env_steps[0]) == 240
    assert int(end.gcl.num_updates[0]) == int(at_freeze.gcl.num_updates[0]) == int(unfrozen.gcl.num_updates[0]) == 40
    moved = [not np.array_equal(np.asarray(a), np.asarray(b))
             for a, b in zip(jax.tree_util.tree_leaves(at_freeze.policy_params), jax.tree_util.tree_leaves(end.policy_params))]
    assert all(moved)
    rows = [json.loads(line) for line in open(tmp_path / "run" / "metrics.jsonl")]
    plain = [json.loads(line) for line in open(os.path.join(run_dir, "metrics.jsonl"))]
    counts = lambda rs: [r["reward_updates"] for r in rs if r["seed"] == 0]  # noqa: E731
    assert counts(rows) == [0, 20, 40, 40, 40, 40] and counts(plain) == [0, 20, 40, 60, 80, 100]
    first = lambda rs: [r["episode_return"] for r in rs if r["env_steps"] == 40]  # noqa: E731
    assert first(rows) == first(plain)  # before any reward update and any rescaled step
    with pytest.raises(cfg.ConfigError, match="gcl.freeze_after"):
        cfg.from_dict(cfg.apply_overrides({}, ["gcl.freeze_after=-5"]))


def test_init_policy_starts_from_the_source_policy_and_keeps_its_scaling(irl_run, tmp_path):
    """reward.init_policy: the IRL policy of seed 1 and its observation scaling start the run, and
    the scaling is not refitted when replay fills (the policy learned with it)."""
    _, run_dir, _ = irl_run
    base = [o for o in TINY_IRL if not o.startswith("gcl.")] + ["train.total_steps=80", "train.checkpoint_every=80"]
    config = cfg.from_dict(cfg.apply_overrides({}, [*base, f"reward.from={run_dir}", "reward.seed=1",
                                                    "reward.init_policy=true"]))
    export = checkpoint.load_export(run_dir)
    source = jax.tree_util.tree_map(lambda x: np.asarray(x)[1], export["policy_params"])
    start = train.make_train(config).init(jax.random.PRNGKey(3))
    for a, b in zip(jax.tree_util.tree_leaves(start.policy_params), jax.tree_util.tree_leaves(source)):
        np.testing.assert_array_equal(np.asarray(a), b)
    runner.run(config, str(tmp_path / "run"), num_seeds=1, progress=False, echo=lambda *a: None)
    _, state, _ = checkpoint.restore(str(tmp_path / "run"))
    np.testing.assert_array_equal(np.asarray(state.scaler.mean[0]), export["scaler"]["mean"][1])
    np.testing.assert_array_equal(np.asarray(state.scaler.std[0]), export["scaler"]["std"][1])
    assert bool(state.scaler.fitted[0]) and int(state.env_steps[0]) == 80
    moved = jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda a, b: not np.array_equal(np.asarray(a)[0], b),
                                                             state.policy_params, source))
    assert any(moved)  # and it learned on from there
    with pytest.raises(cfg.ConfigError, match="reward.init_policy: the policy of .* other networks"):
        train.make_train(cfg.from_dict(cfg.apply_overrides({}, [*base, f"reward.from={run_dir}",
                                                                "reward.init_policy=true", "networks.policy_width=16"])))
    with pytest.raises(cfg.ConfigError, match="reward.init_policy: needs reward.from"):
        cfg.from_dict(cfg.apply_overrides({}, ["reward.init_policy=true"]))


def test_negatives_and_the_reward_encoder_train_end_to_end(irl_run, tmp_path):
    """gcl.negatives (here the demonstrations again, standing in for another behaviour's episodes)
    get a controller of their own, cache rows and a logged return; the reward sees neighbours
    through the shared encoder; three Adam steps per reward update. The policy starts from
    behaviour cloning (gcl.bc_steps) with the demonstrations' scaling, kept for the run."""
    config, _, _ = irl_run
    overrides = [*TINY_IRL, f"gcl.demos={config.gcl.demos}", f"gcl.negatives={config.gcl.demos}",
                 "gcl.negative_batch=3", "networks.reward_encoder=neighbours", "gcl.reward_steps=3",
                 "gcl.bc_steps=20", "train.total_steps=80", "train.checkpoint_every=80"]
    negative_config = cfg.from_dict(cfg.apply_overrides({}, overrides))
    runner.run(negative_config, str(tmp_path / "run"), num_seeds=1, progress=False, echo=lambda *a: None)
    rows = [json.loads(line) for line in open(tmp_path / "run" / "metrics.jsonl")]
    learned = [r for r in rows if r["reward_updates"]]
    assert learned and all(np.isfinite(r["negative_return"]) for r in learned)
    assert rows[-1]["reward_updates"] == 3 * 20   # 3 Adam steps at each of the 20 reward updates
    _, state, _ = checkpoint.restore(str(tmp_path / "run"))
    s = jax.tree_util.tree_map(lambda x: x[0], state)
    assert "NeighbourEncoder_0" in s.gcl.params["params"]
    trainer = train.make_train(negative_config)
    demos = trainer.demo_data()
    k = demos.obs.shape[0] // 2
    assert demos.negatives == k and s.gcl.log_q.shape[0] == 2 + trainer.background_slots
    # The same episodes twice: both controllers are one fit, and their cache rows agree.
    np.testing.assert_allclose(s.gcl.negative_controller.weights, s.gcl.controller.weights, rtol=1e-4, atol=1e-5)
    row = gcl.demo_columns(trainer._controller_fn(s.gcl.negative_controller), demos, s.scaler.apply)
    np.testing.assert_allclose(s.gcl.log_q[1, :demos.num_trajectories], row, rtol=1e-4, atol=1e-3)
    # The scaling is the demonstrations' (never the negatives'), not refitted on replay.
    garbage = dataclasses.replace(demos, obs=demos.obs.at[k:].set(1e3))
    params, scaler = trainer._clone_demos(s.policy_params, jax.random.PRNGKey(0), garbage)
    valid = np.concatenate([np.asarray(demos.obs[i, :demos.length[i]]).reshape(-1, demos.obs.shape[-1])
                            for i in range(k)]).astype(np.float64)
    np.testing.assert_allclose(scaler.mean, valid.mean(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(s.scaler.mean, valid.mean(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(s.scaler.std, np.where(valid.std(0) < 1e-6, 1.0, valid.std(0)), rtol=1e-4, atol=1e-4)
    plain = train.make_train(cfg.from_dict(cfg.apply_overrides({}, [*overrides, "gcl.bc_steps=0"]))).init(
        jax.random.PRNGKey(0))
    cloned = trainer.init(jax.random.PRNGKey(0))
    assert not np.array_equal(cloned.policy_params["params"]["Dense_0"]["kernel"],
                              plain.policy_params["params"]["Dense_0"]["kernel"])
    missing = cfg.from_dict(cfg.apply_overrides({}, [*overrides[:-4], f"gcl.negatives={tmp_path / 'none.npz'}"]))
    with pytest.raises(demos_lib.DemoFileError, match="gcl.negatives: .*none.npz not found"):
        train.make_train(missing)


def test_mean_policy_reward_gives_every_agent_the_school_mean(irl_run, tmp_path):
    """gcl.policy_reward: mean. Replay holds, for every agent, the mean over the agents of the
    current learned reward (at insertion and after each refresh); the GCL returns stay per agent."""
    config, _, _ = irl_run
    overrides = [*TINY_IRL, f"gcl.demos={config.gcl.demos}", "gcl.policy_reward=mean",
                 "train.total_steps=80", "train.checkpoint_every=80"]
    mean_config = cfg.from_dict(cfg.apply_overrides({}, overrides))
    runner.run(mean_config, str(tmp_path / "run"), num_seeds=1, progress=False, echo=lambda *a: None)
    _, state, _ = checkpoint.restore(str(tmp_path / "run"))
    s = jax.tree_util.tree_map(lambda x: x[0], state)
    own = np.asarray(train.make_train(mean_config).reward_fn(s.gcl.params, s.replay.obs, s.replay.action))
    assert own.shape[-1] == 4 and np.std(own, axis=-1).max() > 1e-4   # the agents' own rewards differ
    expected = np.broadcast_to(own.mean(axis=-1, keepdims=True), own.shape)
    np.testing.assert_allclose(s.replay.reward, expected, rtol=1e-5, atol=1e-6)
    rows = [json.loads(line) for line in open(tmp_path / "run" / "metrics.jsonl")]
    assert rows[-1]["reward_updates"] == 20 and np.isfinite(rows[-1]["demo_return"])


def test_background_inserts_puts_the_newest_episodes_in_oldest_first_and_keeps_the_cache_exact(irl_run):
    """With N = 1 (MuJoCo) one insert per reward update left the seeded, untrained-policy episodes
    in a 512 set for 5 M steps (RESULTS session 26); `gcl.background_inserts` puts the k newest."""
    config, run_dir, _ = irl_run
    _, states, _ = checkpoint.restore(run_dir)
    state = jax.tree_util.tree_map(lambda x: x[0], states)
    state = state.replace(gcl=state.gcl.replace(background=state.gcl.background.replace(
        last_insert_step=jnp.int32(-1))))   # every finished episode in replay counts as new
    trainer = train.make_train(dataclasses.replace(config, gcl=dataclasses.replace(config.gcl, background_inserts=2)))
    demos, step = trainer.demo_data(), jnp.int32(config.train.total_steps // config.train.num_envs - 1)
    before = state.gcl.background
    after = trainer._reward_update(state, trainer.hparams(), jax.random.PRNGKey(3), step, demos)
    bg = after.gcl.background
    slots = bg.slots
    assert int(bg.cursor) == (int(before.cursor) + 2) % slots
    newest = replay_lib.finished_episodes(state.replay, 2)
    t = trainer.env.episode_length
    for i, slot in ((1, int(before.cursor)), (0, (int(before.cursor) + 1) % slots)):  # oldest first
        obs, action = replay_lib.episode_steps(state.replay, newest.start[i], newest.env[i], t)
        np.testing.assert_array_equal(bg.obs[slot], obs)
        np.testing.assert_array_equal(bg.action[slot], action)
        assert int(bg.length[slot]) == int(newest.length[i])
    fns = tuple(trainer._controller_fn(c) for c in after.gcl.controllers)
    full = gcl.full_log_q(trainer._policy_log_prob, fns, bg, demos, trainer._rescale(after))
    np.testing.assert_allclose(after.gcl.log_q, full, rtol=1e-4, atol=1e-2)
    with pytest.raises(cfg.ConfigError, match="gcl.background_inserts"):
        cfg.from_dict(cfg.apply_overrides({}, [*TINY_IRL, "gcl.background_inserts=4"]))  # 12 // 4 fish = 3 slots


def test_reward_warmup_trains_the_reward_before_replay_rewards_are_set(irl_run):
    """`gcl.warmup_steps`: K reward steps on fresh minibatches when GCL starts, after the background
    set is seeded and before the replay rewards the policy first learns from are computed."""
    config, run_dir, _ = irl_run
    _, states, _ = checkpoint.restore(run_dir)
    state = jax.tree_util.tree_map(lambda x: x[0], states)
    step = jnp.int32(config.train.total_steps // config.train.num_envs - 1)
    with_warmup = lambda k: train.make_train(dataclasses.replace(  # noqa: E731
        config, gcl=dataclasses.replace(config.gcl, warmup_steps=k)))
    plain_trainer, warm_trainer = with_warmup(0), with_warmup(30)
    demos, hp = plain_trainer.demo_data(), plain_trainer.hparams()
    plain = plain_trainer._start_gcl(state, hp, step, demos)
    warm = warm_trainer._start_gcl(state, hp, step, demos)

    key, k_warmup = jax.random.split(state.key)
    step_from = jax.jit(lambda g, k: gcl.update(  # noqa: E731  (stats: those of the params before the step)
        g, k, hp.gcl, plain_trainer.reward_fn, plain_trainer.reward_optimizer, demos, plain_trainer._rescale(plain),
        config.gcl.demo_batch, config.gcl.background_batch, config.gcl.pooling))
    g = plain.gcl
    for k in jax.random.split(k_warmup, 30):
        g, _ = step_from(g, k)
    for a, b in zip(jax.tree_util.tree_leaves(warm.gcl.params), jax.tree_util.tree_leaves(g.params)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(warm.key, key)
    np.testing.assert_array_equal(plain.key, state.key)  # no warm-up: the key stream of earlier runs
    # Replay rewards come from the warmed reward (refreshed after the warm-up, not before).
    expected = plain_trainer._refresh_rewards(plain.replace(gcl=g), hp)
    np.testing.assert_allclose(warm.replay.reward, expected.replay.reward, rtol=1e-5, atol=1e-6)
    assert not np.allclose(warm.replay.reward, plain.replay.reward)
    assert int(warm.metrics.reward_updates) == int(plain.metrics.reward_updates)  # not a periodic update
    # The objective on the seeded set climbs: the same 64 minibatches, before and after.
    objective = lambda params: np.mean([float(step_from(plain.gcl.replace(params=params), k)[1]["objective"])  # noqa: E731
                                        for k in jax.random.split(jax.random.PRNGKey(7), 64)])
    assert objective(warm.gcl.params) > objective(plain.gcl.params)
    with pytest.raises(cfg.ConfigError, match="gcl.warmup_steps"):
        cfg.from_dict(cfg.apply_overrides({}, [*TINY_IRL, "gcl.warmup_steps=-1"]))


def test_reward_scale_and_offset_set_what_replay_stores_and_leave_the_returns_alone(irl_run):
    """`vracer.reward_scale` c (RESULTS session 27) and `vracer.reward_offset` b (session 40): the
    policy trains on c (r + b) with r the learned reward, in the inserted step and in every refreshed
    one; the learned-return metric stays the reward's own."""
    config, run_dir, _ = irl_run
    _, states, _ = checkpoint.restore(run_dir)
    state = jax.tree_util.tree_map(lambda x: x[0], states)
    trainer = train.make_train(config)
    hp = trainer.hparams()
    scaled_hp = hp.replace(vracer=hp.vracer.replace(reward_scale=jnp.float32(3.0)))
    step = jnp.int32(config.train.total_steps // config.train.num_envs)
    plain, tripled = (trainer.iteration(state, h, step) for h in (hp, scaled_hp))
    row = int(step) % state.replay.rows
    np.testing.assert_array_equal(np.asarray(tripled.replay.reward[row]), 3.0 * np.asarray(plain.replay.reward[row]))
    assert np.any(np.asarray(plain.replay.reward[row]) != 0.0)
    np.testing.assert_array_equal(tripled.episodes.learned, plain.episodes.learned)
    np.testing.assert_array_equal(tripled.metrics.learned_returns, plain.metrics.learned_returns)
    np.testing.assert_array_equal(tripled.metrics.returns, plain.metrics.returns)
    plain, tripled = (trainer._refresh_rewards(state, h) for h in (hp, scaled_hp))
    np.testing.assert_array_equal(np.asarray(tripled.replay.reward), 3.0 * np.asarray(plain.replay.reward))
    # with an offset: c (r + b), at insertion and at refresh
    shifted_hp = hp.replace(vracer=hp.vracer.replace(reward_scale=jnp.float32(3.0), reward_offset=jnp.float32(0.25)))
    plain, shifted = (trainer.iteration(state, h, step) for h in (hp, shifted_hp))
    np.testing.assert_allclose(np.asarray(shifted.replay.reward[row]), 3.0 * (np.asarray(plain.replay.reward[row]) + 0.25),
                               rtol=1e-6)
    np.testing.assert_array_equal(shifted.metrics.learned_returns, plain.metrics.learned_returns)
    plain, shifted = (trainer._refresh_rewards(state, h) for h in (hp, shifted_hp))
    np.testing.assert_allclose(np.asarray(shifted.replay.reward), 3.0 * (np.asarray(plain.replay.reward) + 0.25),
                               rtol=1e-6)
    with pytest.raises(cfg.ConfigError, match="vracer.reward_scale"):
        cfg.from_dict(cfg.apply_overrides({}, ["vracer.reward_scale=0"]))


def test_gcl_config_errors(tmp_path):
    with pytest.raises(cfg.ConfigError, match="gcl.pooling"):
        cfg.from_dict(cfg.apply_overrides({}, ["gcl.pooling=some"]))
    with pytest.raises(cfg.ConfigError, match="reward.from"):
        cfg.from_dict(cfg.apply_overrides({}, ["gcl.enabled=true", f"reward.from={tmp_path}"]))
    with pytest.raises(cfg.ConfigError, match="not a run directory"):
        train.make_train(cfg.from_dict(cfg.apply_overrides({}, [*TINY_IRL[:4], f"reward.from={tmp_path}"])))
    with pytest.raises(cfg.ConfigError, match="gcl.bc_steps: behaviour cloning needs gcl.enabled"):
        cfg.from_dict(cfg.apply_overrides({}, ["gcl.bc_steps=10"]))
    bad = tmp_path / "demos.npz"
    np.savez(bad, obs=np.zeros((1, 3, 4, 5), np.float32))
    with pytest.raises(demos_lib.DemoFileError, match="demos.npz"):
        train.make_train(cfg.from_dict(cfg.apply_overrides({}, [*TINY_IRL, f"gcl.demos={bad}"])))
    assert envs.make("swarm").obs_dim == 35


def test_analyze_cli_writes_the_report(irl_run, tmp_path, capsys):
    from imarl_jax import analyze
    _, run_dir, _ = irl_run
    analyze.main(["--run", run_dir, "--seed", "1", "--out", str(tmp_path / "report"), "--no-animation"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for name in ("training_return", "training_rotation", "training_learned_return", "demo_vs_background", "order_parameters", "trajectories",
                 "final_configuration", "reward_sensitivity", "reward_per_fish"):
        assert name in out["figures"]
        assert os.path.getsize(tmp_path / "report" / f"{name}.png") > 1000
    page = open(tmp_path / "report" / "report.html").read()
    assert page.count("<img") == len(out["figures"]) and "gcl" in page
    rows = [json.loads(line) for line in open(os.path.join(run_dir, "metrics.jsonl"))]
    detail = rows[-1]["episodes_detail"]
    assert len(detail["return"]) == len(detail["end_step"]) == len(detail["rotation"]) == 4  # 20 iterations x 2 envs / T 10


def test_demos_from_run_records_the_policy_in_the_demo_format(irl_run, tmp_path, capsys):
    _, run_dir, _ = irl_run
    out = str(tmp_path / "expert.npz")
    demos_lib.main(["from-run", "--run", run_dir, "--seed", "1", "--episodes", "2", "--out", out])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    d = demos_lib.load(out, env_name="swarm", num_agents=4)
    assert d.obs.shape == (2, 10, 4, d.obs.shape[-1]) and summary["episodes"] == 2
    assert np.all(d.lengths == 10) and d.meta["source_seed"] == 1
    np.testing.assert_allclose(d.rewards.mean(axis=2).sum(axis=1), np.asarray(d.meta["returns"]), rtol=1e-5)
    # The global reward is the rotation after each step over T (10); the recorded rotation is that of s_t.
    np.testing.assert_allclose(10 * d.rewards[:, :-1].mean(axis=2), d.extras["rotation"][:, 1:], rtol=1e-4, atol=1e-5)
    assert d.meta["source_env_steps"] == 240  # the latest export by default; --step takes a kept checkpoint
    older = str(tmp_path / "older.npz")
    demos_lib.main(["from-run", "--run", run_dir, "--step", "120", "--episodes", "1", "--out", older])
    assert demos_lib.load(older, env_name="swarm", num_agents=4).meta["source_env_steps"] == 120


def test_demos_from_run_with_action_noise_records_a_perturbed_demonstrator(irl_run, tmp_path):
    """D-REX-style counter-examples: the same key without noise gives the mean action's episodes;
    with noise every action moves off the mean by a spread near the asked one, inside the box."""
    _, run_dir, _ = irl_run
    clean, noisy = str(tmp_path / "clean.npz"), str(tmp_path / "noisy.npz")
    demos_lib.main(["from-run", "--run", run_dir, "--episodes", "4", "--out", clean])
    demos_lib.main(["from-run", "--run", run_dir, "--episodes", "4", "--out", noisy, "--action-noise", "0.3"])
    a, b = demos_lib.load(clean, env_name="swarm", num_agents=4), demos_lib.load(noisy, env_name="swarm", num_agents=4)
    assert a.meta["action_noise"] == 0 and b.meta["action_noise"] == 0.3
    np.testing.assert_array_equal(a.obs[:, 0], b.obs[:, 0])   # the same resets: only the actions differ
    policy = evaluate.load_policy(run_dir)[0].policy
    low, high = np.asarray(policy.low), np.asarray(policy.high)
    assert np.all(b.actions >= low) and np.all(b.actions <= high)
    # The noise on the first step's actions, where both share the observation: mean-action ones
    # inside the box are moved by about 0.3 half-widths (clipping only shrinks it).
    shift = (b.actions[:, 0] - a.actions[:, 0]) / ((high - low) / 2)
    assert 0.15 < np.std(shift) <= 0.3 * 1.3 and np.all(np.abs(shift) > 0)
    with pytest.raises(cfg.ConfigError, match="action-noise"):
        demos_lib.record_from_run(run_dir, noisy, episodes=1, action_noise=-1.0)


def test_program_allocates_nothing_replay_sized_beyond_the_state(tmp_path):
    """The one-off rescaling of replay (moments, then (obs - mean) / std) made a second buffer of
    the stored observations, and in the branch that also starts GCL XLA copied them twice more:
    the 4-seed, 24-neighbour swarm program needed 48 GB for a 14 GB state on an H100 (session 13).
    With 120 features and long episodes the observations dominate every other array, so XLA's
    temporary buffers must stay well below them (before the fix: 2.3 times them; now 0.19)."""
    config = cfg.from_dict(cfg.apply_overrides({}, [
        *TINY_IRL, "env.num_fish=25", "env.num_neighbours=24", "env.episode_length=100", "gcl.background_size=50",
        "replay.capacity=8000", "gcl.refresh_chunk=500", f"gcl.demos={tmp_path / 'demos.npz'}"]))
    runner.ensure_demos(config)
    trainer = train.make_train(config)
    hp, demos = trainer.hparams(), trainer.demo_data()
    state = jax.eval_shape(lambda: train.init_states(trainer, [0, 1]))
    n = trainer.learning_starts() + 2 * trainer.block_length  # the scaler fit and GCL start run
    memory = train.make_advance(trainer, n).lower(state, hp, jnp.int32(0), demos).compile().memory_analysis()
    steps = state.replay.steps  # obs | action | mu_mean | mu_std | reward
    obs_bytes = steps.size // steps.shape[-1] * state.replay.obs_dim * steps.dtype.itemsize
    assert memory.temp_size_in_bytes < 0.5 * obs_bytes, (memory.temp_size_in_bytes, obs_bytes)


def test_rank_correlation_is_spearman_with_ties_and_none_where_undefined():
    """The pick's `rank_correlation` against scipy's float64 Spearman, ties included."""
    from scipy import stats
    from imarl_jax import selection
    rng = np.random.default_rng(0)
    for a, b in [(rng.normal(size=40), rng.normal(size=40)),
                 (rng.integers(0, 4, 30).astype(float), rng.integers(0, 3, 30).astype(float)),
                 ([1.0, 2.0, 3.0], [3.0, 1.0, 2.0])]:
        assert selection.rank_correlation(a, b) == pytest.approx(stats.spearmanr(a, b).statistic, abs=1e-12)
    assert selection.rank_correlation([1.0, 2.0, 3.0, 4.0], [2.0, 4.0, 6.0, 9.0]) == pytest.approx(1.0)
    assert selection.rank_correlation([1.0, 2.0], [2.0, 1.0]) is None
    assert selection.rank_correlation([1.0, 1.0, 1.0], [1.0, 2.0, 3.0]) is None


def test_selection_scores_every_policy_under_every_seed_reward_and_picks_per_reward(irl_run, tmp_path, capsys):
    """`imarl_jax.selection`: each candidate's episodes scored under each juror's reward equal a
    brute force (recorded rollout + `imarl_jax.reward`), the jury score is the float64 mean of the
    per-juror z-scores, and candidates on the same reward (an IRL seed and a transfer of it) form
    one group whatever run directory they sit in."""
    from imarl_jax import selection
    config, run_dir, _ = irl_run
    base = [o for o in TINY_IRL if not o.startswith("gcl.")] + ["train.total_steps=80", "train.checkpoint_every=80"]
    transfer = cfg.from_dict(cfg.apply_overrides({}, [*base, f"reward.from={run_dir}", "reward.seed=1"]))
    runner.run(transfer, str(tmp_path / "transfer"), num_seeds=1, progress=False, echo=lambda *a: None)
    reports, picks = selection.select([run_dir, run_dir], [run_dir, str(tmp_path / "transfer")], episodes=2)
    jurors = [f"{run_dir}#0", f"{run_dir}#1"]  # the run named twice sits once
    assert [(r["run"], r["seed"]) for r in reports] == [(run_dir, 0), (run_dir, 1), (str(tmp_path / "transfer"), 0)]
    assert [r["trained_on"] for r in reports] == [jurors[0], jurors[1], jurors[1]]
    demos = demos_lib.load(config.gcl.demos)
    returns, demo_returns = np.zeros((2, 3)), np.zeros(2)
    for k in range(2):
        model = reward_lib.load(run_dir, seed=k)
        demo_returns[k] = np.asarray(model.returns(demos.obs, demos.actions, demos.lengths), np.float64).mean()
        for c, (run, i) in enumerate([(run_dir, 0), (run_dir, 1), (str(tmp_path / "transfer"), 0)]):
            trainer, params, scaler, _, _ = evaluate.load_policy(run, i)
            traj = evaluate.rollout_policy(trainer, params, scaler, jax.random.PRNGKey(12345), 2, record=True)
            returns[k, c] = np.asarray(model.returns(traj["obs"], traj["action"]), np.float64).mean()
            assert reports[c]["learned_returns"][jurors[k]] == pytest.approx(returns[k, c], rel=1e-5, abs=1e-5)
    z = (returns - demo_returns[:, None]) / returns.std(axis=1, keepdims=True)
    np.testing.assert_allclose([r["jury_score"] for r in reports], z.mean(axis=0), rtol=1e-4, atol=1e-5)
    assert [p["group"] for p in picks] == jurors and [p["candidates"] for p in picks] == [1, 2]
    best = max(reports[1:], key=lambda r: r["jury_score"])
    assert picks[1]["pick"] == {"run": best["run"], "seed": best["seed"]}
    assert picks[1]["pick_return_mean"] == best["return_mean"]
    assert picks[1]["best_return_mean"] == max(r["return_mean"] for r in reports[1:])
    assert picks[1]["rank_correlation"] is None  # two candidates: undefined
    # The CLI prints the same lines; a run that learned no reward cannot judge.
    selection.main(["--rewards", run_dir, "--candidates", run_dir, "--episodes", "2"])
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(lines) == 4 and lines[-1]["group"] == jurors[1]
    # RUN@STEP: an earlier checkpoint of each IRL seed joins its seed's group (it trained on an
    # earlier state of that reward), scored as that checkpoint's policy rolled out.
    early = checkpoint.steps(run_dir)[0]
    assert early < config.train.total_steps
    reports, picks = selection.select([run_dir], [f"{run_dir}@{early}", run_dir], episodes=2)
    assert [(r["run"], r["seed"]) for r in reports] == [(f"{run_dir}@{early}", 0), (f"{run_dir}@{early}", 1),
                                                         (run_dir, 0), (run_dir, 1)]
    assert [r["trained_on"] for r in reports] == [*jurors, *jurors]
    assert [p["candidates"] for p in picks] == [2, 2]
    assert reports[0]["env_steps"] == early
    model = reward_lib.load(run_dir, seed=0)
    trainer, params, scaler, _, _ = evaluate.load_policy(run_dir, 0, step=early)
    traj = evaluate.rollout_policy(trainer, params, scaler, jax.random.PRNGKey(12345), 2, record=True)
    np.testing.assert_allclose(reports[0]["learned_returns"][jurors[0]],
                               np.asarray(model.returns(traj["obs"], traj["action"]), np.float64).mean(), rtol=1e-5)
    reports, _ = selection.select([f"{run_dir}@{early}"], [run_dir], episodes=1)  # an earlier reward judges
    assert set(reports[0]["learned_returns"]) == {f"{run_dir}@{early}#0", f"{run_dir}@{early}#1"}
    with pytest.raises(cfg.ConfigError, match="no checkpoint at step 7"):
        selection.select([f"{run_dir}@7"], [run_dir], episodes=1)
    with pytest.raises(cfg.ConfigError, match="--rewards: .*transfer did not learn a reward"):
        selection.select([str(tmp_path / "transfer")], [run_dir], episodes=1)
    with pytest.raises(cfg.ConfigError, match="at least two policies"):
        selection.select([run_dir], [str(tmp_path / "transfer")], episodes=1)
    with pytest.raises(SystemExit) as stop:
        selection.main(["--rewards", str(tmp_path / "nowhere"), "--candidates", run_dir])
    assert stop.value.code == 2 and "nowhere: not a run directory" in capsys.readouterr().err


def test_warm_start_folds_the_biases_into_a_folded_bias_policy(irl_run, tmp_path):
    """networks.folded_bias from a run without it: the same policy and value on every observation,
    Adam's moments folded the same way (the restore checks every shape)."""
    from imarl_jax import warm_start
    source_config, run_dir, _ = irl_run
    overrides = [*TINY_IRL, f"gcl.demos={source_config.gcl.demos}", "train.seed=1", f"warm_start.from={run_dir}",
                 "warm_start.step=120", "train.total_steps=200", "networks.folded_bias=true"]
    trainer = train.make_train(warm_start.resolve(cfg.from_dict(cfg.apply_overrides({}, overrides))))
    start = warm_start.apply(trainer, train.init_states(trainer, [1]), [1], echo=lambda *a: None)
    source = jax.tree_util.tree_map(lambda x: np.asarray(x)[1], checkpoint.load_export(run_dir, 120)["policy_params"])
    obs = jax.random.normal(jax.random.PRNGKey(3), (5, trainer.env.obs_dim))
    folded = jax.tree_util.tree_map(lambda x: x[0], start.policy_params)
    for a, b in zip(train.make_train(source_config).policy.apply(source, obs), trainer.policy.apply(folded, obs)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert folded["params"]["Dense_0"]["kernel"].shape[0] == source["params"]["Dense_0"]["kernel"].shape[0] + 1
    out = str(tmp_path / "folded")
    runner.run(trainer.config, out, num_seeds=1, progress=False, echo=lambda *a: None)   # and it trains
    rows = [json.loads(line) for line in open(os.path.join(out, "metrics.jsonl"))]
    assert rows[-1]["env_steps"] == 200 and np.isfinite(rows[-1]["loss"])


def test_a_run_saved_before_folded_bias_was_the_default_restores_as_it_was_trained(irl_run, tmp_path):
    """A config.yaml without `networks.folded_bias` (saved before session 54) reads as false in a run
    directory, where the parameters have the plain shapes, and as the new default true elsewhere."""
    _, run_dir, _ = irl_run
    old = tmp_path / "old"
    shutil.copytree(run_dir, old, ignore=shutil.ignore_patterns("checkpoints"))
    text = (old / "config.yaml").read_text()
    assert "  folded_bias: false\n" in text
    (old / "config.yaml").write_text(text.replace("  folded_bias: false\n", ""))
    assert cfg.load_config(str(old / "config.yaml")).networks.folded_bias
    assert not cfg.load_run_config(str(old)).networks.folded_bias
    assert not cfg.load_run_config(str(old / "config.yaml"), ["env.num_fish=4"]).networks.folded_bias
    assert cfg.load_run_config(str(old), ["networks.folded_bias=true"]).networks.folded_bias
    (trainer, params, *_), (same_trainer, same_params, *_) = (evaluate.load_policy(d, 1) for d in (str(old), run_dir))
    obs = jnp.zeros((3, trainer.env.obs_dim))
    for a, b in zip(trainer.policy.apply(params, obs), same_trainer.policy.apply(same_params, obs)):
        np.testing.assert_array_equal(a, b)


def test_warm_start_goes_on_from_a_light_export_and_refills_replay_first(irl_run, tmp_path):
    """warm_start.from / .step: seed 1 of the IRL run goes on from its export at step 120 (parameters,
    Adam moments, scaling, ReF-ER state, counters restored; no replay), takes no policy update until
    replay holds start_size steps again, counts steps on from 120, and resumes from its own checkpoint
    without the source; from a sweep's export `warm_start.point` picks the grid point's rows, and a
    sweep goes on from one of the same points point by point."""
    from imarl_jax import warm_start
    _, run_dir, _ = irl_run
    overrides = [*TINY_IRL, f"gcl.demos={irl_run[0].gcl.demos}", "train.seed=1", f"warm_start.from={run_dir}",
                 "warm_start.step=120", "train.total_steps=200"]
    config = warm_start.resolve(cfg.from_dict(cfg.apply_overrides({}, overrides)))
    trainer = train.make_train(config)
    export = checkpoint.load_export(run_dir, 120)
    start = warm_start.apply(trainer, train.init_states(trainer, [1]), [1], echo=lambda *a: None)
    for tree, key in ((start.policy_params, "policy_params"), (start.gcl.params, "reward_params")):
        for a, b in zip(jax.tree_util.tree_leaves(tree), jax.tree_util.tree_leaves(export[key])):
            np.testing.assert_array_equal(np.asarray(a)[0], np.asarray(b)[1])
    assert int(start.policy_opt.count[0]) == int(export["policy_opt"]["count"][1]) > 0
    assert int(start.env_steps[0]) == 120 and int(start.refer.num_updates[0]) == int(export["policy_updates"][1])
    assert int(start.gcl.num_updates[0]) == int(export["reward_updates"][1])
    assert trainer.learning_starts() == 60 + train.make_train(irl_run[0]).learning_starts()
    out = str(tmp_path / "warm")
    runner.run(config, out, num_seeds=1, progress=False, echo=lambda *a: None)
    rows = [json.loads(line) for line in open(os.path.join(out, "metrics.jsonl"))]
    assert [r["env_steps"] for r in rows] == [160, 200] and rows[0]["seed"] == 1
    _, state, _ = checkpoint.restore(out)
    # of the 40 iterations since the start, 20 refill replay (start_size 40 / 2 envs), 20 update
    done = int(export["policy_updates"][1]) + int(trainer.updates_before(jnp.int32(100)))
    assert int(state.refer.num_updates[0]) == done > int(export["policy_updates"][1])
    assert int(state.gcl.num_updates[0]) > int(export["reward_updates"][1])
    assert cfg.load_config(os.path.join(out, "config.yaml")).warm_start.step == 120
    resumed = dataclasses.replace(cfg.load_config(os.path.join(out, "config.yaml")),
                                  train=dataclasses.replace(config.train, total_steps=240))
    runner.run(resumed, out, num_seeds=1, resume=True, progress=False, echo=lambda *a: None)
    assert int(checkpoint.load_export(out)["env_steps"][0]) == 240
    # an export from before the Adam moments were exported: parameters restored, Adam afresh, said so
    old = tmp_path / "old"
    shutil.copytree(run_dir, old, ignore=shutil.ignore_patterns("checkpoints"))
    npz = old / "exports" / "120.npz"
    with np.load(npz) as f:
        kept = {k: f[k] for k in f.files if not k.startswith(("policy_opt/", "reward_opt/", "refer/"))}
    np.savez(npz, **kept)
    said = []
    old_config = dataclasses.replace(config, warm_start=dataclasses.replace(config.warm_start, from_run=str(old)))
    fresh = warm_start.apply(dataclasses.replace(trainer, config=old_config),
                             train.init_states(trainer, [1]), [1], echo=said.append)
    assert int(fresh.policy_opt.count[0]) == 0 and "Adam starts afresh" in said[0]
    # a copy holding the latest export alone (exports/ left behind, as a light copy may): the step
    # resolves to that export's, and the export loads for it (session 47's device run failed here)
    alone = tmp_path / "alone"
    alone.mkdir()
    for name in ("config.yaml", checkpoint.EXPORT):
        shutil.copy(os.path.join(run_dir, name), alone / name)
    latest = int(checkpoint.load_export(run_dir)["meta"]["step"])
    assert checkpoint.export_steps(str(alone)) == [latest]
    alone_overrides = [o for o in overrides if not o.startswith(("warm_start.step=", "train.total_steps="))]
    for extra in ([], [f"warm_start.step={latest}"]):
        alone_config = warm_start.resolve(cfg.from_dict(cfg.apply_overrides(
            {}, [*alone_overrides, f"warm_start.from={alone}", f"train.total_steps={latest + 40}", *extra])))
        assert alone_config.warm_start.step == latest
        moved = warm_start.apply(dataclasses.replace(trainer, config=alone_config), train.init_states(trainer, [1]), [1],
                                 echo=lambda *a: None)
        assert int(moved.env_steps[0]) == latest
    # a sweep's export (rows point-major: 2 points x the run's seeds): warm_start.point picks the rows
    sweep = tmp_path / "sweep"
    shutil.copytree(run_dir, sweep, ignore=shutil.ignore_patterns("checkpoints"))
    with np.load(sweep / "exports" / "120.npz") as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays.pop("meta")))
    arrays = {k: np.concatenate([v, v + 1 if k.startswith("policy_params/") else v]) for k, v in arrays.items()}
    np.savez(sweep / "exports" / "120.npz", meta=np.array(json.dumps({**meta, "seeds": meta["seeds"] * 2})), **arrays)
    grid = [{"vracer.learning_rate": 1e-4}, {"vracer.learning_rate": 3e-4}]
    with open(sweep / "grid.json", "w") as f:
        json.dump({"points": grid, "seeds": meta["seeds"]}, f)
    with pytest.raises(cfg.ConfigError, match="is a sweep of 2 grid points; set warm_start.point"):
        warm_start.resolve(cfg.from_dict(cfg.apply_overrides({}, [*overrides, f"warm_start.from={sweep}"])))
    with pytest.raises(cfg.ConfigError, match="warm_start.point: 2 is out of range"):
        warm_start.resolve(cfg.from_dict(cfg.apply_overrides({}, [*overrides, f"warm_start.from={sweep}",
                                                                  "warm_start.point=2"])))
    point_config = warm_start.resolve(cfg.from_dict(cfg.apply_overrides(
        {}, [*overrides, f"warm_start.from={sweep}", "warm_start.point=1"])))
    picked = warm_start.apply(dataclasses.replace(trainer, config=point_config), train.init_states(trainer, [1]), [1],
                              echo=lambda *a: None)
    for a, b in zip(jax.tree_util.tree_leaves(picked.policy_params), jax.tree_util.tree_leaves(export["policy_params"])):
        np.testing.assert_allclose(np.asarray(a)[0], np.asarray(b)[1] + 1, rtol=1e-6)
    # a sweep goes on from a sweep of the same points, point by point
    sweep_overrides = [*overrides, f"warm_start.from={sweep}"]
    sweep_config = warm_start.resolve(cfg.from_dict(cfg.apply_overrides({}, sweep_overrides)), grid)
    point_configs = [cfg.from_dict(cfg.apply_overrides({}, [*sweep_overrides, f"vracer.learning_rate={p['vracer.learning_rate']}"]))
                     for p in grid]
    hp = train.batch_hparams([train.hparams_of(c) for c in point_configs], 1)
    both = warm_start.apply(dataclasses.replace(trainer, config=sweep_config), train.init_states(trainer, [1, 1], hp),
                            [1, 1], echo=lambda *a: None, points=2)
    for a, b in zip(jax.tree_util.tree_leaves(both.policy_params), jax.tree_util.tree_leaves(export["policy_params"])):
        np.testing.assert_allclose(np.asarray(a), np.stack([np.asarray(b)[1], np.asarray(b)[1] + 1]), rtol=1e-6)
    with pytest.raises(cfg.ConfigError, match="this sweep's grid points .* are not those of"):
        warm_start.resolve(cfg.from_dict(cfg.apply_overrides({}, sweep_overrides)), grid[::-1])
    with pytest.raises(cfg.ConfigError, match="drop warm_start.point"):
        warm_start.resolve(cfg.from_dict(cfg.apply_overrides({}, [*sweep_overrides, "warm_start.point=0"])), grid)
    bad = {"warm_start.step=130": "no export at step 130 \\(kept: 120, 240\\)",
           "train.seed=5": None, f"warm_start.from={tmp_path}": "not a run directory"}
    for override, message in bad.items():
        c = cfg.from_dict(cfg.apply_overrides({}, [*overrides, override]))
        if message is None:
            with pytest.raises(cfg.ConfigError, match=r"seeds \[5\] are not in"):
                t = train.make_train(warm_start.resolve(c))
                warm_start.apply(t, train.init_states(t, [5]), [5])
        else:
            with pytest.raises(cfg.ConfigError, match=message):
                warm_start.resolve(c)
    with pytest.raises(cfg.ConfigError, match="warm_start.step: needs warm_start.from"):
        cfg.from_dict(cfg.apply_overrides({}, ["warm_start.step=120"]))
    with pytest.raises(cfg.ConfigError, match="warm_start.point: needs warm_start.from"):
        cfg.from_dict(cfg.apply_overrides({}, ["warm_start.point=1"]))
    latest = warm_start.resolve(cfg.from_dict(cfg.apply_overrides({}, [*overrides[:-2], "train.total_steps=400"])))
    assert latest.warm_start.step == 240


def test_absorbing_state_prices_a_termination_in_the_objective_and_in_the_policy_value(irl_run, tmp_path, capsys):
    """gcl.absorbing (DAC): a trajectory that terminates at step L < T earns the absorbing state's
    learned reward for its T - L remaining steps, in GCL's returns, in `LearnedReward`'s (discounted)
    returns and in evaluate's learned return; replay gives a terminal step gamma c (r_abs + b) / (1 -
    gamma) on top of c (r + b), at insertion and at refresh; a reward without the absorbing input
    warm-starts into one with it unchanged on every state."""
    from imarl_jax import warm_start
    _, run_dir, _ = irl_run
    overrides = [*TINY_IRL, f"gcl.demos={irl_run[0].gcl.demos}", "gcl.absorbing=true", f"warm_start.from={run_dir}",
                 "warm_start.step=240", "train.total_steps=320", "train.seed=1"]
    config = warm_start.resolve(cfg.from_dict(cfg.apply_overrides({}, overrides)))
    trainer = train.make_train(config)
    said = []
    state = jax.tree_util.tree_map(lambda x: x[0], warm_start.apply(trainer, train.init_states(trainer, [1]), [1],
                                                                     echo=said.append))
    assert "extended with a zero weight on the absorbing flag" in said[0]
    plain = train.make_train(irl_run[0])
    source = jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)[1]), checkpoint.load_export(run_dir)["reward_params"])
    obs = jax.random.normal(jax.random.PRNGKey(0), (5, trainer.env.obs_dim))
    np.testing.assert_allclose(trainer.reward_fn(state.gcl.params, obs, None), plain.reward_fn(source, obs, None),
                               rtol=1e-6, atol=1e-7)
    # Give the absorbing flag a weight, so that r_abs differs from every state's reward.
    params = jax.tree_util.tree_map(lambda x: x, state.gcl.params)
    kernel = params["params"]["MLP_0"]["Dense_0"]["kernel"]
    params["params"]["MLP_0"]["Dense_0"]["kernel"] = kernel.at[-1].set(3.0)
    state = state.replace(gcl=state.gcl.replace(params=params))
    r_abs = float(trainer.absorbing_fn(params))
    assert abs(r_abs - float(trainer.reward_fn(params, jnp.zeros((1, trainer.env.obs_dim)), None)[0])) > 1e-3

    # GCL's returns: sum over the L valid steps + (T - L) r_abs, against a float64 NumPy sum
    t = trainer.env.episode_length
    lengths = jnp.asarray([t, 3, 7])
    batch_obs = jax.random.normal(jax.random.PRNGKey(1), (3, t, trainer.env.obs_dim))
    mask = jnp.arange(t)[None, :] < lengths[:, None]
    batch = gcl.Batch(obs=batch_obs, action=jnp.zeros((3, t, trainer.env.act_dim)), mask=mask,
                      columns=jnp.zeros(3, jnp.int32), slots=jnp.zeros(0, jnp.int32))
    got = gcl.trajectory_returns(trainer.reward_fn, params, batch, trainer.absorbing_fn)
    per_step = np.asarray(trainer.reward_fn(params, batch_obs, None), np.float64)
    want = [per_step[i, :int(n)].sum() + (t - int(n)) * r_abs for i, n in enumerate(lengths)]
    np.testing.assert_allclose(got, want, rtol=1e-5)
    # LearnedReward of raw observations: the same padding, discounted too
    learned = gcl.LearnedReward(params=params, mean=state.scaler.mean, std=state.scaler.std,
                                network=trainer.reward_network, state_action=False)
    raw = batch_obs[:, :, None] * state.scaler.std + state.scaler.mean           # [K, T, N = 1, D]
    discounted = learned.discounted_returns(raw, jnp.zeros(raw.shape[:-1] + (trainer.env.act_dim,)), 0.9, lengths)
    want = [sum(0.9 ** k * (per_step[i, k] if k < int(n) else r_abs) for k in range(t)) for i, n in enumerate(lengths)]
    np.testing.assert_allclose(discounted[:, 0], want, rtol=1e-4)
    # evaluate: a rollout's learned return counts the absorbing steps after the first done
    done = np.zeros((2, t), bool)
    done[0, 3] = True
    summary = evaluate.summarise({"reward": np.zeros((2, t, 1)), "done": done, "learned_reward": np.ones((2, t, 1)),
                                  "learned_absorbing": np.full((2, t), -0.25)})
    assert summary["learned_returns"] == [4 - 0.25 * (t - 4), float(t)]

    # replay: terminal steps get the value of staying in the absorbing state, at refresh ...
    hp = trainer.hparams()
    hp = hp.replace(vracer=hp.vracer.replace(reward_scale=jnp.float32(2.0), reward_offset=jnp.float32(0.1)))
    terminated = jnp.zeros(state.replay.terminated.shape, bool).at[3, 1].set(True)
    state = state.replace(replay=state.replay.with_fields(terminated=terminated))
    refreshed = trainer._refresh_rewards(state, hp)
    own = np.asarray(trainer.reward_fn(params, state.replay.obs, state.replay.action), np.float64)
    gamma = float(hp.vracer.gamma)
    want = 2.0 * (own + 0.1)
    want[3, 1] += gamma * 2.0 * (r_abs + 0.1) / (1 - gamma)
    np.testing.assert_allclose(refreshed.replay.reward, want, rtol=1e-5, atol=1e-5)
    # ... and at insertion
    rows = trainer._policy_reward_rows(jnp.ones((2, 4)), hp, jnp.asarray([False, True]), jnp.float32(r_abs))
    np.testing.assert_allclose(rows, [[2.2] * 4, [2.2 + gamma * 2.0 * (r_abs + 0.1) / (1 - gamma)] * 4], rtol=1e-5)
    # and the run trains end to end with it
    runner.run(config, str(tmp_path / "absorbing"), num_seeds=1, progress=False, echo=lambda *a: None)
    rows = [json.loads(line) for line in open(tmp_path / "absorbing" / "metrics.jsonl")]
    assert rows[-1]["env_steps"] == 320 and np.isfinite(rows[-1]["demo_return"])
    assert np.isfinite(rows[-1]["absorbing_reward"])  # r_abs is logged beside demo_level, only with the flag
    plain = [json.loads(line) for line in open(os.path.join(run_dir, "metrics.jsonl"))]
    assert any("demo_level" in row for row in plain) and not any("absorbing_reward" in row for row in plain)
    # `imarl_jax.reward` prints r_abs, and its reward per step counts the valid steps only
    data = np.load(config.gcl.demos)
    cut = str(tmp_path / "cut.npz")
    lengths = np.arange(data["obs"].shape[0]) % t + 1
    np.savez(cut, **{k: data[k] for k in data.files if k != "lengths"}, lengths=lengths)
    reward_lib.main(["--run", str(tmp_path / "absorbing"), "--demos", cut])
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    model = reward_lib.load(str(tmp_path / "absorbing"))
    assert line["absorbing_reward"] == [pytest.approx(float(model.absorbing_reward(data["obs"][0, 0, 0],
                                                                                    data["actions"][0, 0, 0])))]
    per_step = np.asarray(model(data["obs"], data["actions"]), np.float64)
    valid = np.broadcast_to(np.arange(per_step.shape[1])[None, :, None] < lengths[:, None, None], per_step.shape)
    np.testing.assert_allclose(line["reward_per_step"][0], per_step[valid].mean(), rtol=1e-5)
