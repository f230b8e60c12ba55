"""Figure functions on tiny synthetic arrays; the running band against NumPy."""

import json
import os

import matplotlib
import numpy as np

from imarl_jax import analyze, metrics, plots


def test_running_band_against_numpy():
    values = np.arange(10, dtype=float)
    median, lo, hi = plots.running_band(values, window=4)
    assert median[0] == 0 and median[9] == np.median(values[6:10])
    assert lo[9] == np.percentile(values[6:10], 10) and hi[9] == np.percentile(values[6:10], 90)


def test_every_figure_draws_labelled_axes(tmp_path):
    rng = np.random.default_rng(0)
    t, n = 30, 5
    pos = np.cumsum(rng.normal(size=(t, n, 3)), axis=0)
    head = rng.normal(size=(t, n, 3))
    head /= np.linalg.norm(head, axis=-1, keepdims=True)
    r, p = rng.uniform(size=t), rng.uniform(size=t)
    steps = np.arange(40) * 10.0
    figures = [
        plots.training_curves({"seed 0": (steps, rng.normal(size=40))}, "return", "t", reference=1.0, reference_label="x"),
        plots.demo_vs_background({"seed 0": (steps, steps * 0.1, steps * 0.05)}),
        plots.interval_curves({"seed 0": (steps, steps * 0.2), "seed 1": (steps, -steps)}, "learned return", "t"),
        plots.demo_vs_background({"seed 0": (steps, steps * 0.1, steps * 0.05, steps * 0.07)}),
        plots.order_parameters([("a", r, p), ("b", p, r)]),
        plots.trajectory_projections([("a", pos)]),
        plots.final_configuration([("a", pos[-1], head[-1]), ("b", pos[0], head[0])]),
        plots.reward_sensitivity(np.linspace(-3, 3, 7), {"t = 1": (np.zeros(7), np.ones(7))}),
        plots.per_fish_reward(rng.normal(size=n), 500),
        plots.validation(steps, rng.normal(size=40), rng.normal(size=40), 3.0, "hopper"),
        plots.validation(steps, rng.normal(size=40), None, None, "hopper",
                         evaluations={"policy mean, MJX": (steps[::10], np.ones(4), np.ones(4))}),
    ]
    assert "policy mean, MJX" in [t.get_text() for t in figures[-1].axes[0].get_legend().get_texts()]
    assert "seed 0 negatives" in [t.get_text() for t in figures[3].axes[0].get_legend().get_texts()]
    for i, fig in enumerate(figures):
        for ax in fig.axes:
            # A twin axis (validation's learned-reward scale) shares the x axis it does not draw.
            assert (ax.get_xlabel() or not ax.xaxis.get_visible()) and ax.get_ylabel(), (i, ax.get_title())
        fig.savefig(tmp_path / f"{i}.png")
        matplotlib.pyplot.close(fig)
    gif = plots.animate(pos, head, str(tmp_path / "a.gif"), every=10)
    assert os.path.getsize(gif) > 0


def test_rotate_about_z_keeps_z_and_norm():
    v = np.array([[1.0, 0.0, 0.5], [0.3, -0.4, 0.1]])
    out = np.asarray(analyze.rotate_about_z(v, np.pi / 2))
    np.testing.assert_allclose(out[0], [0.0, 1.0, 0.5], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), np.linalg.norm(v, axis=-1), rtol=1e-6)


def test_first_crossing_of_the_running_median():
    steps = np.arange(1, 301, dtype=np.float64) * 1000
    values = np.where(np.arange(300) < 150, 0.1, 0.9)  # jumps at episode 150
    # The median of the last 100 exceeds 0.8 once more than half of them are 0.9: episode 200.
    assert analyze.first_crossing(steps, values, 0.8) == steps[200]
    assert analyze.first_crossing(steps, values, 0.95) is None
    assert analyze.first_crossing(steps[:0], values[:0], 0.8) is None
    # A warm-started run whose first episodes are high, then fall: a window of one or a few
    # episodes is not the milestone, only a full one is.
    warm = np.concatenate([[0.9, 0.85], np.full(200, 0.6)])
    assert analyze.first_crossing(steps[:202], warm, 0.8) is None
    assert analyze.first_crossing(steps[:50], np.full(50, 0.9), 0.8) is None  # fewer than 100 episodes


def test_metrics_of_a_resumed_killed_run_count_each_interval_once(tmp_path):
    """A job killed after logging past its last checkpoint, resumed: the intervals logged twice
    count once, with the resumed run's row (files written before `truncate` existed)."""
    rows = [{"seed": s, "env_steps": t, "episode_return": float(t + s), "wall_time": w}
            for t, w in ((10, 1.0), (20, 2.0), (30, 3.0)) for s in (0, 1)]
    rows += [{"seed": s, "env_steps": 30, "episode_return": -1.0, "wall_time": 0.5} for s in (0, 1)]
    with open(tmp_path / "metrics.jsonl", "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in rows)
    got = metrics.read(str(tmp_path))
    assert [(r["env_steps"], r["seed"]) for r in got] == [(10, 0), (10, 1), (20, 0), (20, 1), (30, 0), (30, 1)]
    assert [r["episode_return"] for r in got if r["env_steps"] == 30] == [-1.0, -1.0]
    assert metrics.truncate(str(tmp_path), 20) == 2.0
    assert [r["env_steps"] for r in metrics.read(str(tmp_path))] == [10, 10, 20, 20]


def test_checkpoint_evaluations_from_evaluate_lines(tmp_path):
    import pytest

    from envs.schema import ConfigError
    path = tmp_path / "evaluation.jsonl"
    row = lambda seed, step, mean, **kw: json.dumps(  # noqa: E731
        {"run": "r", "seed": seed, "env_steps": step, "policy": "mean", "return_mean": mean, "return_std": 1.0, **kw})
    lines = [row(0, 200, 5.0), row(0, 100, 3.0), row(1, 100, 9.0), row(0, 200, 6.0),  # 200 again: the last wins
             row(0, 100, 4.0, gymnasium="Hopper-v4"), row(0, 300, 0.0, policy="sample"),
             row(0, 300, 0.0, env_overrides=["env.solver_iterations=100"]), ""]
    path.write_text("\n".join(lines) + "\n")
    got = analyze.checkpoint_evaluations(str(path), seed=0)
    assert sorted(got) == ["policy mean, Hopper-v4", "policy mean, MJX"]
    at, mean, std = got["policy mean, MJX"]
    assert at.tolist() == [100, 200] and mean.tolist() == [3.0, 6.0] and std.tolist() == [1.0, 1.0]
    assert got["policy mean, Hopper-v4"][1].tolist() == [4.0]
    assert analyze.checkpoint_evaluations(str(tmp_path / "none.jsonl"), seed=0) == {}
    # A sweep's lines carry their grid point: seed 0 of point 1 is not seed 0 of point 0.
    path.write_text("\n".join([row(0, 100, 1.0, point=0), row(0, 100, 2.0, point=1), row(0, 200, 7.0)]) + "\n")
    assert analyze.checkpoint_evaluations(str(path), seed=0, point=1)["policy mean, MJX"][1].tolist() == [2.0]
    assert analyze.checkpoint_evaluations(str(path), seed=0)["policy mean, MJX"][1].tolist() == [7.0]
    path.write_text(lines[0] + "\n" + '{"seed": 0}' + "\n")
    with pytest.raises(ConfigError, match="evaluation.jsonl: line 2 is not an evaluate summary"):
        analyze.checkpoint_evaluations(str(path), seed=0)
