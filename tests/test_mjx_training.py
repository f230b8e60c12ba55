"""Training on an MJX task end to end (its own module, so pytest-xdist can run it beside the
parity tests of test_mjx.py: it is the suite's longest test, nearly all MuJoCo compilation)."""

import json

import numpy as np
import pytest

pytest.importorskip("mujoco.mjx")
pytest.importorskip("gymnasium")


@pytest.mark.slow
def test_hopper_trains_records_demonstrations_and_is_refereed(tmp_path):
    """The training loop on an MJX task (one agent, episodes that terminate early or are truncated)
    end to end: train with checkpoints, record expert demonstrations, evaluate in Gymnasium.
    (Resuming is tested on the swarm; MJX states in checkpoints by the zero-size test of test_mjx.py.)"""
    from imarl_jax import config as cfg, demos, evaluate, runner
    small = ["train.num_envs=4", "train.log_every=128", "train.checkpoint_every=128", "train.progress=false",
             "replay.capacity=1024", "replay.start_size=256", "replay.refresh_every=32", "vracer.batch_size=16",
             "networks.policy_width=16", "env.episode_length=50", "train.eval_episodes=0"]
    run_dir = str(tmp_path / "hopper")
    config = cfg.load_config("configs/hopper_rl.yaml", small + ["train.total_steps=512"])
    summary = runner.run(config, run_dir, echo=lambda *a: None)
    assert summary["finished"] and summary["env_steps"] == 512 and summary["checkpoint"] == 512
    rows = [r for r in map(json.loads, open(f"{run_dir}/metrics.jsonl")) if r["episodes"] > 0]
    assert rows and all(np.isfinite(r["episode_return"]) for r in rows)
    lengths = [r["episode_length"] for r in rows]
    assert min(lengths) < 50 and max(lengths) <= 50  # a young hopper falls (terminations); none runs past 50
    out = str(tmp_path / "expert.npz")
    demos.record_from_run(run_dir, out, episodes=2)
    d = demos.load(out, env_name="hopper", num_agents=1)
    assert d.obs.shape == (2, 50, 1, 11) and np.all(d.lengths <= 50)
    refereed = evaluate.evaluate_in_gymnasium(run_dir, "Hopper-v4", episodes=2)
    assert len(refereed["returns"]) == 2 and np.isfinite(refereed["return_mean"])
    assert len(refereed["lengths"]) == 2 and 1 <= min(refereed["lengths"]) and max(refereed["lengths"]) < 1000  # it falls
    assert refereed["length_mean"] == np.mean(refereed["lengths"])
