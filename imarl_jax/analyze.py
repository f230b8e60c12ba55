"""A run report from any run directory: the paper's figures as PNGs and one report.html.

    python -m imarl_jax.analyze --run runs/NAME [--seed i] [--out runs/NAME/report] [--no-animation]

Reads only `config.yaml`, `metrics.jsonl`, the light export `export.npz` (or a checkpoint when
there is no export) and, when present, `evaluation.jsonl` (lines of `imarl_jax.evaluate` for
checkpoints, appended by the user; the MuJoCo validation figure marks them), so a run trained on
a GPU is analysed on a CPU; nothing is retrained. The episodes it shows are rolled out afresh with
the policy mean (and, for the demonstrations, read from the run's demonstration file when it is
present, else simulated with the zone model).
"""

from __future__ import annotations

import argparse
import base64
import html
import json
import os
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import yaml

from imarl_jax import evaluate, metrics as metrics_lib, plots
from imarl_jax.config import cli_main, load_run_config, to_plain

SENSITIVITY_TIMES = (1, 10, 500)
REWARD_TIME = 500


def episode_series(rows: list[dict], seed: int, key: str, point: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(end step, value) of every logged episode of one seed (of grid point `point` in a sweep's
    run: its seeds repeat in every point); interval means for runs whose metrics predate
    per-episode records."""
    mine = [r for r in rows if r["seed"] == seed and r.get("point") == point]
    if mine and "episodes_detail" in mine[0]:
        steps = [s for r in mine for s in r["episodes_detail"]["end_step"]]
        values = [v for r in mine for v in r["episodes_detail"].get(key, [])]
        return np.asarray(steps[:len(values)], np.float64), np.asarray(values, np.float64)
    kept = [(r["env_steps"], r[key]) for r in mine if r.get(key) is not None]
    return np.asarray([k[0] for k in kept], np.float64), np.asarray([k[1] for k in kept], np.float64)


def _grid_text(grid: dict) -> str:
    return ", ".join(f"{k.split('.')[-1]} {v}" for k, v in grid.items())


def first_crossing(steps: np.ndarray, values: np.ndarray, threshold: float, window: int = 100) -> float | None:
    """The first episode end step at which the running median of the last `window` episodes (the
    plotted curve) exceeds `threshold`; None if it never does. Only full windows count: the median
    of a warm-started run's first few episodes is not the milestone (RESULTS session 52)."""
    if len(values) < window:
        return None
    median = plots.running_band(values, window)[0]
    above = window - 1 + np.nonzero(median[window - 1:] > threshold)[0]
    return float(steps[above[0]]) if above.size else None


def rotate_about_z(vectors: jax.Array, angle: jax.Array) -> jax.Array:
    c, s = jnp.cos(angle), jnp.sin(angle)
    x, y, z = vectors[..., 0], vectors[..., 1], vectors[..., 2]
    return jnp.stack([c * x - s * y, s * x + c * y, z], axis=-1)


def reward_sensitivity(env, model, positions: jax.Array, headings: jax.Array, actions: jax.Array,
                       delta_phi: jax.Array) -> tuple[np.ndarray, np.ndarray]:
    """For each fish i and angle d: rotate fish i's heading by d about z, observe, and take fish
    i's learned reward; returns mean and std over fish [M] (positions, headings [N, 3])."""
    from envs.swarm import SwarmState
    n = positions.shape[0]

    def one(i, d):
        h = headings.at[i].set(rotate_about_z(headings[i], d))
        obs = env.observe(SwarmState(positions=positions, headings=h, t=jnp.int32(0)))
        return model(obs[i], actions[i])

    grid = jax.jit(jax.vmap(lambda i: jax.vmap(lambda d: one(i, d))(delta_phi)))(jnp.arange(n))   # [N, M]
    grid = np.asarray(grid)
    return grid.mean(axis=0), grid.std(axis=0)


def _demo_episodes(config, env, count: int) -> list[dict]:
    from envs import swarm
    from imarl_jax import demos as demos_lib
    path = config.gcl.demos
    if config.gcl.enabled and os.path.exists(path):
        d = demos_lib.load(path, env_name="swarm")
        return [{"label": f"demonstration {k}", "obs": d.obs[k], "actions": d.actions[k],
                 "positions": d.extras["positions"][k], "headings": d.extras["headings"][k],
                 "rotation": d.extras["rotation"][k], "polarization": d.extras["polarization"][k]}
                for k in range(min(count, d.num_episodes))]
    roll = jax.jit(jax.vmap(lambda k: swarm.rollout_expert(env, k)))
    traj = jax.device_get(roll(jax.random.split(jax.random.PRNGKey(2024), count)))
    return [{"label": f"zone model {k}", **{key: traj[key][k] for key in
                                             ("obs", "actions", "positions", "headings", "rotation", "polarization")}}
            for k in range(count)]


def checkpoint_evaluations(path: str, seed: int, point: int | None = None
                           ) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Policy-mean evaluations of a run's checkpoints from `evaluation.jsonl` (lines printed by
    `imarl_jax.evaluate`, appended by the user), for the seed `seed` (and in a sweep the grid
    point `point`): label ("MJX" or the Gymnasium id) -> (env steps, mean return, std), one point
    per step (the last line wins). Evaluations in a changed environment (`--set`) or of the
    sampled policy are left out."""
    from envs.schema import ConfigError
    if not os.path.exists(path):
        return {}
    points: dict[str, dict[int, tuple[float, float]]] = {}
    with open(path) as f:
        for number, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
                step, mean, std = int(row["env_steps"]), float(row["return_mean"]), float(row["return_std"])
                # Lines without "policy" come from evaluate before --sample existed: the mean.
                if (row["seed"] != seed or row.get("point") != point or row.get("policy", "mean") != "mean"
                        or row.get("env_overrides")):
                    continue
                points.setdefault("policy mean, " + row.get("gymnasium", "MJX"), {})[step] = (mean, std)
            except (ValueError, KeyError, TypeError) as err:
                raise ConfigError(f"{path}: line {number} is not an evaluate summary ({err})") from None
    out = {}
    for label, by_step in points.items():
        at = np.asarray(sorted(by_step))
        out[label] = (at, np.asarray([by_step[a][0] for a in at]), np.asarray([by_step[a][1] for a in at]))
    return out


def analyze(run_dir: str, seed: int = 0, out: str | None = None, episodes: int = 2, animation: bool = True) -> dict:
    out = out or os.path.join(run_dir, "report")
    os.makedirs(out, exist_ok=True)
    config = load_run_config(run_dir)
    rows = metrics_lib.read(run_dir)
    trainer, params, scaler, seeds, export = evaluate.load_policy(run_dir, seed)
    env = trainer.env
    swarm_env = config.env.name == "swarm"
    figures: dict[str, str] = {}

    def save(name: str, fig) -> None:
        path = os.path.join(out, f"{name}.png")
        fig.savefig(path, dpi=90)
        plots.plt.close(fig)
        figures[name] = path

    # Every batch element: a seed, or in a sweep's run a (grid point, seed).
    elements = [(i, s, evaluate.batch_label(run_dir, i)) for i, s in enumerate(seeds)]
    name = lambda s, b: (f"{_grid_text(b['grid'])}, seed {s}" if b else f"seed {s}")  # noqa: E731

    # Training curves of every seed.
    for key, label in (("return", "environment return"), ("rotation", "time-averaged rotation")):
        if key == "rotation" and not swarm_env:
            continue
        curves = {name(s, b): episode_series(rows, s, key, b.get("point")) for _, s, b in elements}
        save(f"training_{key}", plots.training_curves(curves, label, f"Training episodes: {label}"))
    learned_rows = {name(s, b): [r for r in rows if r["seed"] == s and r.get("point") == b.get("point")
                                 and r.get("learned_return") is not None] for _, s, b in elements}
    if any(learned_rows.values()):  # trained on a learned reward (IRL or transfer)
        curves = {k: (np.asarray([r["env_steps"] for r in v]), np.asarray([r["learned_return"] for r in v]))
                  for k, v in learned_rows.items()}
        save("training_learned_return", plots.interval_curves(
            curves, "learned-reward return per agent", "Training episodes under the reward they learned from"))
    if config.gcl.enabled:
        curves = {}
        for _, s, b in elements:
            mine = [r for r in rows if r["seed"] == s and r.get("point") == b.get("point")
                    and r.get("demo_return") is not None]
            curves[name(s, b)] = (np.asarray([r["env_steps"] for r in mine]),
                                   np.asarray([r["demo_return"] for r in mine]),
                                   np.asarray([r["background_return"] for r in mine]))
            if mine and "negative_return" in mine[0]:
                curves[name(s, b)] += (np.asarray([r["negative_return"] for r in mine]),)
        save("demo_vs_background", plots.demo_vs_background(curves))

    model = None
    if config.gcl.enabled and "reward_params" in export:
        from imarl_jax import reward as reward_lib
        model = reward_lib.load(run_dir, seed)

    numbers: dict = {"run": run_dir, "seed": seeds[seed], **elements[seed][2],
                     "env_steps": int(np.asarray(export["env_steps"])[seed])}
    if swarm_env:  # the paper's milestone: running median of training-episode rotation above 0.8
        numbers["steps_to_rotation_median_0.8"] = {
            name(s, b): first_crossing(*episode_series(rows, s, "rotation", b.get("point")), 0.8)
            for _, s, b in elements}
    learned = jax.device_get(evaluate.rollout_policy(trainer, params, scaler, jax.random.PRNGKey(7), episodes,
                                                     record=True))
    numbers["evaluation"] = evaluate.summarise(learned)
    if swarm_env:
        from envs import swarm
        policy_eps = [{"label": f"learned policy {k}", "obs": learned["obs"][k], "actions": learned["action"][k],
                       "positions": learned["positions"][k], "headings": learned["headings"][k],
                       "rotation": np.asarray(swarm.rotation(learned["positions"][k], learned["headings"][k])),
                       "polarization": np.asarray(swarm.polarization(learned["headings"][k]))}
                      for k in range(episodes)]
        shown = _demo_episodes(config, env, 2) + policy_eps[:2]
        save("order_parameters", plots.order_parameters([(e["label"], e["rotation"], e["polarization"]) for e in shown]))
        save("trajectories", plots.trajectory_projections([(e["label"], e["positions"]) for e in shown]))
        save("final_configuration", plots.final_configuration(
            [(e["label"], e["positions"][-1], e["headings"][-1]) for e in shown]))
        if animation:
            figures["animation"] = plots.animate(policy_eps[0]["positions"], policy_eps[0]["headings"],
                                                 os.path.join(out, "learned_policy.gif"))
        if model is not None:
            demo = shown[0]
            t_max = demo["positions"].shape[0] - 1
            delta_phi = jnp.linspace(-jnp.pi, jnp.pi, 61)
            curves = {}
            for t in SENSITIVITY_TIMES:
                tt = min(t, t_max)
                curves[f"t = {tt}"] = reward_sensitivity(env, model, jnp.asarray(demo["positions"][tt]),
                                                         jnp.asarray(demo["headings"][tt]),
                                                         jnp.asarray(demo["actions"][tt]), delta_phi)
            save("reward_sensitivity", plots.reward_sensitivity(np.asarray(delta_phi), curves))
            t = min(REWARD_TIME, t_max)
            per_fish = np.asarray(model(jnp.asarray(demo["obs"][t]), jnp.asarray(demo["actions"][t])))
            save("reward_per_fish", plots.per_fish_reward(per_fish, t))
            numbers["reward_per_fish_t"] = {"t": t, "mean": float(per_fish.mean()), "std": float(per_fish.std())}
    elif config.gcl.enabled:
        point = elements[seed][2].get("point")
        steps, returns = episode_series(rows, seeds[seed], "return", point)
        mine = [r for r in rows if r["seed"] == seeds[seed] and r.get("point") == point
                and r.get("background_return") is not None]
        learned_return = np.interp(steps, [r["env_steps"] for r in mine], [r["background_return"] for r in mine]) \
            if mine else None
        expert = None
        if os.path.exists(config.gcl.demos):
            from imarl_jax import demos as demos_lib
            d = demos_lib.load(config.gcl.demos)
            expert = float(d.rewards.sum(axis=1).mean())
        evaluations = checkpoint_evaluations(os.path.join(run_dir, "evaluation.jsonl"), seeds[seed], point)
        if evaluations:
            numbers["checkpoint_evaluations"] = {k: {"env_steps": v[0].tolist(), "return_mean": v[1].tolist()}
                                                 for k, v in evaluations.items()}
        save("validation", plots.validation(steps, returns, learned_return, expert,
                                            f"{config.env.name}: IRL validation", evaluations=evaluations))
    numbers["final_metrics"] = [{k: v for k, v in r.items() if k != "episodes_detail"}
                                for r in rows if r["env_steps"] == max(q["env_steps"] for q in rows)]
    with open(os.path.join(out, "numbers.json"), "w") as f:
        json.dump(numbers, f, indent=1, default=float)
    report = write_html(os.path.join(out, "report.html"), run_dir, config, numbers, figures)
    return {"report": report, "figures": figures, "numbers": os.path.join(out, "numbers.json")}


def analyze_sweep(run_dir: str, out: str | None = None) -> dict:
    """Final metric (rotation on the swarm, else the return) of every grid point and seed against
    each swept value, over all groups of the sweep."""
    out = out or os.path.join(run_dir, "report")
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(run_dir, "sweep.json")) as f:
        plan = json.load(f)
    finals = []  # (values of the point, final metric)
    metric = None
    for group in plan["groups"]:
        group_dir = os.path.join(run_dir, group["dir"])
        if not os.path.exists(os.path.join(group_dir, "metrics.jsonl")):
            continue
        rows = metrics_lib.read(group_dir)
        last = max(r["env_steps"] for r in rows)
        for r in rows:
            if r["env_steps"] != last:
                continue
            metric = metric or ("rotation" if "rotation" in r else "episode_return")
            finals.append(({**group["static"], **r.get("grid", {})}, r.get(metric)))
    figures = {}
    for key, values in plan["grid"].items():
        per_value = [[m for point, m in finals if point.get(key) == v and m is not None] for v in values]
        fig = plots.sweep_values(key, values, per_value, metric or "metric")
        path = os.path.join(out, f"sweep_{key.replace('.', '_')}.png")
        fig.savefig(path, dpi=90)
        plots.plt.close(fig)
        figures[key] = path
    numbers = {"run": run_dir, "metric": metric, "points": [{"values": p, metric or "metric": m} for p, m in finals]}
    with open(os.path.join(out, "sweep.json"), "w") as f:
        json.dump(numbers, f, indent=1)
    return {"figures": figures, "numbers": os.path.join(out, "sweep.json")}


def write_html(path: str, run_dir: str, config, numbers: dict, figures: dict[str, str]) -> str:
    """One self-contained page: figures inlined as base64, then the config and the numbers."""
    parts = [f"<html><head><meta charset='utf-8'><title>{html.escape(run_dir)}</title></head><body>",
             f"<h1>Run report: {html.escape(run_dir)}</h1>"]
    ev = numbers.get("evaluation", {})
    summary = {"seed": numbers["seed"], "env_steps": numbers["env_steps"],
               "evaluation return (policy mean)": ev.get("return_mean"),
               "evaluation rotation per episode": ev.get("rotation")}
    parts.append("<h2>Summary</h2><table border='1' cellpadding='4'>" + "".join(
        f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(json.dumps(v, default=float))}</td></tr>"
        for k, v in summary.items()) + "</table>")
    for name, fig_path in figures.items():
        mime = "image/gif" if fig_path.endswith(".gif") else "image/png"
        with open(fig_path, "rb") as f:
            data = base64.b64encode(f.read()).decode()
        parts.append(f"<h2>{html.escape(name.replace('_', ' '))}</h2><img src='data:{mime};base64,{data}'>")
    parts.append("<h2>Config</h2><pre>" + html.escape(yaml.safe_dump(to_plain(config), sort_keys=False)) + "</pre>")
    parts.append("<h2>Numbers</h2><pre>" + html.escape(json.dumps(numbers, indent=1, default=float)) + "</pre>")
    parts.append("</body></html>")
    with open(path, "w") as f:
        f.write("\n".join(parts))
    return path


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m imarl_jax.analyze", description=__doc__.split("\n")[0])
    parser.add_argument("--run", required=True)
    parser.add_argument("--seed", type=int, default=0,
                        help="index of the seed whose episodes are shown (a sweep's: grid point x seed)")
    parser.add_argument("--out", default=None, help="output folder (default RUN/report)")
    parser.add_argument("--episodes", type=int, default=2, help="learned-policy episodes rolled out")
    parser.add_argument("--no-animation", action="store_true")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        from envs.schema import ConfigError
        raise ConfigError("--episodes: must be >= 1")
    if os.path.exists(os.path.join(args.run, "sweep.json")):
        result = analyze_sweep(args.run, args.out)
        swept = {"sweep": result["numbers"], "figures": sorted(result["figures"].values())}
        if not os.path.exists(os.path.join(args.run, "metrics.jsonl")):
            print(json.dumps(swept))
            return
        # A grid of traced values only is one program whose run directory is the sweep's own:
        # it gets the full report as well, every grid point x seed a panel.
        result = analyze(args.run, args.seed, args.out, args.episodes, animation=not args.no_animation)
        print(json.dumps({**swept, "report": result["report"], "figures": swept["figures"] + sorted(result["figures"])}))
        return
    result = analyze(args.run, args.seed, args.out, args.episodes, animation=not args.no_animation)
    print(json.dumps({"report": result["report"], "figures": sorted(result["figures"])}))


main = cli_main(main)

if __name__ == "__main__":
    main()
