"""Demonstration datasets: the file format, loading with checks, and generation.

File format (`.npz`), K episodes of T steps and N agents:
    obs [K,T,N,obs_dim] float32, actions [K,T,N,act_dim] float32, rewards [K,T,N] float32
    swarm only: positions, headings [K,T,N,3], rotation, polarization [K,T] (all float32)
    optional: lengths [K] integer, valid steps of episodes that ended early (default: all T)
    meta: a JSON string (environment name and parameters, seeds, radii, acceptance rate, version)
Index t of every array describes the state s_t that obs[t] observes and the action taken there;
rewards[t] is the environment reward of that transition.

    python -m imarl_jax.demos swarm --num 50 --min-rotation 0.8 --seed 0 --out data/swarm_milling.npz
    python -m imarl_jax.demos swarm --tune ...   # CMA-ES on the radii first (SPEC section 1)
    python -m imarl_jax.demos from-run --run runs/NAME --episodes 100 --out data/NAME_expert.npz
    python -m imarl_jax.demos random --num 20 --out runs/neg/random.npz   # swarm: uniform random turns
    python -m imarl_jax.demos merge A.npz B.npz --out AB.npz   # the episodes of both, one file
    python -m imarl_jax.demos scale FILE --scale 0.3 --out CLUMP.npz   # swarm: each school packed or widened
    python -m imarl_jax.demos summary FILE [FILE ...] [--from-step 500]   # swarm: order and geometry
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import swarm
from envs.schema import ConfigError
from imarl_jax import __version__
from imarl_jax.config import apply_overrides, cli_main

SWARM_KEYS = ("positions", "headings", "rotation", "polarization")
CORE_KEYS = ("obs", "actions", "rewards", "meta")

# CMA-ES search box (SPEC section 1): r_r, delta r_o = r_o - r_r, delta r_a = r_a - r_o.
RADII_LOW = np.array([0.6, 0.0, 0.0])
RADII_HIGH = np.array([2.0, 20.0, 20.0])


class DemoFileError(ConfigError):
    """A demonstration file that is missing, malformed or made for another environment."""


@dataclasses.dataclass(frozen=True)
class Demos:
    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    meta: dict
    extras: dict  # swarm: positions, headings, rotation, polarization
    lengths: np.ndarray  # [K] int32

    @property
    def num_episodes(self) -> int:
        return self.obs.shape[0]


# ----------------------------------------------------------------------------- file format


def save(path: str, arrays: dict[str, np.ndarray], meta: dict) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp.npz"
    np.savez(tmp, meta=np.array(json.dumps(meta)), **{k: np.asarray(v) for k, v in arrays.items()})
    os.replace(tmp, path)  # atomic: a crash never leaves a half-written demo file behind


def load(path: str, env_name: str | None = None, obs_dim: int | None = None,
         act_dim: int | None = None, num_agents: int | None = None) -> Demos:
    """Read and check a demo file; any problem raises `DemoFileError` naming the file."""
    def fail(problem: str) -> None:
        raise DemoFileError(f"{path}: {problem}")

    if not os.path.exists(path):
        fail("demonstration file not found")
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except Exception as e:  # zip/npz corruption, truncation
        fail(f"not a readable .npz file ({type(e).__name__})")
    missing = [k for k in CORE_KEYS if k not in data]
    if missing:
        fail(f"missing arrays: {', '.join(missing)}")
    try:
        meta = json.loads(str(data.pop("meta")))
    except json.JSONDecodeError:
        fail("meta is not valid JSON")
    if not isinstance(meta, dict) or "env" not in meta:
        fail("meta has no 'env' entry")
    made_for = meta["env"].get("name")
    if env_name is not None and made_for != env_name:
        fail(f"made for environment {made_for!r}, not {env_name!r}")
    if obs_dim is None or act_dim is None:
        # The environment recorded in meta fixes the dimensions the arrays must have.
        options = {k: v for k, v in meta["env"].items() if k != "name"}
        try:
            made = envs.make(made_for, **options)
        except ConfigError as e:
            fail(f"meta describes an environment that cannot be built ({e})")
        obs_dim = made.obs_dim if obs_dim is None else obs_dim
        act_dim = made.act_dim if act_dim is None else act_dim
    obs, actions, rewards = data["obs"], data["actions"], data["rewards"]
    if obs.ndim != 4:
        fail(f"obs has shape {list(obs.shape)}, expected [K, T, N, obs_dim]")
    k, t, n, _ = obs.shape
    expected = {"obs": (k, t, n, obs_dim), "actions": (k, t, n, act_dim),
                "rewards": (k, t, n)}
    if made_for == "swarm":
        expected.update(positions=(k, t, n, 3), headings=(k, t, n, 3), rotation=(k, t), polarization=(k, t))
    if num_agents is not None and n != num_agents:
        fail(f"has {n} agents per step, the environment has {num_agents}")
    if k == 0 or t == 0:
        fail("holds no episodes")
    for key, shape in expected.items():
        if key not in data:
            fail(f"missing array {key}")
        array = data[key]
        if array.shape != shape:
            fail(f"{key} has shape {list(array.shape)}, expected {list(shape)}")
        if array.dtype != np.float32:
            fail(f"{key} has dtype {array.dtype}, expected float32")
        if not np.all(np.isfinite(array)):
            fail(f"{key} contains NaN or infinite values")
    extras = {key: data[key] for key in SWARM_KEYS if key in data}
    lengths = data.get("lengths", np.full((k,), t))
    if lengths.shape != (k,) or not np.issubdtype(lengths.dtype, np.integer):
        fail(f"lengths must be {k} integers, got shape {list(lengths.shape)} and dtype {lengths.dtype}")
    if np.any(lengths < 1) or np.any(lengths > t):
        fail(f"lengths must lie in [1, {t}]")
    return Demos(obs=obs, actions=actions, rewards=rewards, meta=meta, extras=extras,
                 lengths=lengths.astype(np.int32))


def merge(paths: Sequence[str], out: str) -> str:
    """One file with the episodes of all `paths`, in order (e.g. two kinds of `gcl.negatives`).
    They must share environment, steps, agents and dimensions; the merged meta keeps the first
    file's environment (which fixes the dimensions) and every source's own meta."""
    parts = [load(path) for path in paths]
    first = parts[0]
    for path, part in zip(paths[1:], parts[1:]):
        if part.meta["env"].get("name") != first.meta["env"].get("name"):
            raise DemoFileError(f"{path}: made for environment {part.meta['env'].get('name')!r}, "
                                f"not {first.meta['env'].get('name')!r} as {paths[0]}")
        if part.obs.shape[1:] != first.obs.shape[1:] or part.actions.shape[1:] != first.actions.shape[1:]:
            raise DemoFileError(f"{path}: episodes of shape {list(part.obs.shape[1:])}, not "
                                f"{list(first.obs.shape[1:])} as {paths[0]}")
        if set(part.extras) != set(first.extras):
            raise DemoFileError(f"{path}: records {sorted(part.extras)}, not {sorted(first.extras)} as {paths[0]}")
    arrays = {key: np.concatenate([getattr(p, key) for p in parts]) for key in ("obs", "actions", "rewards", "lengths")}
    arrays.update({key: np.concatenate([p.extras[key] for p in parts]) for key in first.extras})
    meta = {"env": first.meta["env"], "package_version": __version__,
            "merged_from": [{"file": os.path.abspath(path), "episodes": p.num_episodes, "meta": p.meta}
                            for path, p in zip(paths, parts)]}
    save(out, arrays, meta)
    return out


def scale_swarm(path: str, out: str, scale: float) -> str:
    """The swarm episodes of `path` with every school's positions scaled by `scale` about its centre
    at each step and the observations recomputed from them; headings, actions, rewards, rotation
    and polarization stay (the order parameters and the rotation reward are scale-free).

    Why: a probe of learned rewards and a source of negatives that needs no policy to find it.
    Scale < 1 packs the demonstrated mill into a clump no demonstration is near; the frozen
    24-neighbour rewards whose policies fell below 0.8 paid a policy's clump above the
    demonstrations (RESULTS session 64). Scale > 1 widens the mill."""
    if not scale > 0:
        raise ConfigError(f"--scale: {scale} is out of range; must be > 0")
    demos = load(path, env_name="swarm")
    if "positions" not in demos.extras:
        raise DemoFileError(f"{path}: not swarm episodes: no positions and headings recorded")
    env = envs.make("swarm", **{k: v for k, v in demos.meta["env"].items() if k != "name"})
    k, attraction = env.params.num_neighbours, env.zone.attraction

    def episode(positions, headings):   # [T, N, 3] -> scaled positions, observations [T, N, 5 k]
        centre = jnp.mean(positions, axis=1, keepdims=True)
        scaled = centre + scale * (positions - centre)
        obs = jax.vmap(lambda p, h: swarm.nearest_neighbour_features(p, h, k, attraction))(scaled, headings)
        return scaled, obs
    positions, obs = jax.jit(lambda p, h: jax.lax.map(lambda ph: episode(*ph), (p, h)))(
        jnp.asarray(demos.extras["positions"]), jnp.asarray(demos.extras["headings"]))
    arrays = {"obs": np.asarray(obs, np.float32), "actions": demos.actions, "rewards": demos.rewards,
              "lengths": demos.lengths, **demos.extras, "positions": np.asarray(positions, np.float32)}
    meta = {"env": demos.meta["env"], "package_version": __version__,
            "scaled_from": {"file": os.path.abspath(path), "scale": scale, "meta": demos.meta}}
    save(out, arrays, meta)
    return out


# ----------------------------------------------------------------------------- generation


def zone_from_radii(radii: jax.Array, field_of_view: float) -> swarm.Zone:
    """CMA-ES variables (r_r, delta r_o, delta r_a) -> zone parameters."""
    r_r = radii[0]
    r_o = r_r + radii[1]
    return swarm.Zone(repulsion=r_r, orientation=r_o, attraction=r_o + radii[2],
                      field_of_view=jnp.asarray(field_of_view, jnp.float32))


def mean_rotation(env: swarm.SwarmEnv, radii: jax.Array, keys: jax.Array, nearest: int | None = None) -> jax.Array:
    """Time-averaged rotation over whole episodes, averaged over replicate keys (`nearest`: see
    `swarm.rollout_expert`)."""
    zone = zone_from_radii(radii, env.params.field_of_view)
    per_episode = jax.vmap(lambda k: swarm.rollout_expert(env, k, zone, record=False, nearest=nearest)
                           ["rotation"].mean())(keys)
    return per_episode.mean()


def tune_radii(env: swarm.SwarmEnv, key: jax.Array, generations: int = 20, population: int = 32,
               replicates: int = 4, progress: bool = True, nearest: int | None = None) -> tuple[np.ndarray, list[dict]]:
    """CMA-ES (evosax) maximising time-averaged rotation over the three radii (SPEC section 1).

    Search runs in the unit cube mapped onto the box; returns the best radii and the history.
    `nearest` tunes the zone model restricted to that many nearest neighbours (analysis)."""
    from evosax.algorithms import CMA_ES

    low, high = jnp.asarray(RADII_LOW, jnp.float32), jnp.asarray(RADII_HIGH, jnp.float32)
    to_radii = lambda x: low + (high - low) * jnp.clip(x, 0.0, 1.0)  # noqa: E731
    strategy = CMA_ES(population_size=population, solution=jnp.zeros(3))
    params = strategy.default_params.replace(std_init=jnp.float32(0.3))
    start = (jnp.asarray([env.params.repulsion_radius, env.params.orientation_width,
                          env.params.attraction_width]) - low) / (high - low)
    key, k_init = jax.random.split(key)
    state = strategy.init(k_init, start, params)

    @jax.jit
    def fitness(population_x, k):
        keys = jax.random.split(k, replicates)  # common random numbers across the population
        return jax.vmap(lambda x: mean_rotation(env, to_radii(x), keys, nearest))(population_x)

    history, best_value, best_radii = [], -np.inf, np.asarray(to_radii(start))
    bar = _progress(generations, "CMA-ES generations", progress)
    for generation in range(generations):
        key, k_ask, k_eval, k_tell = jax.random.split(key, 4)
        xs, state = strategy.ask(k_ask, state, params)
        values = fitness(xs, k_eval)
        state, _ = strategy.tell(k_tell, xs, -values, state, params)  # evosax minimises
        i = int(jnp.argmax(values))
        if float(values[i]) > best_value:
            best_value, best_radii = float(values[i]), np.asarray(to_radii(xs[i]))
        history.append({"generation": generation, "best": float(values[i]), "mean": float(values.mean()),
                        "radii": np.asarray(to_radii(xs[i])).tolist()})
        bar.update(1)
        bar.set_postfix(best=f"{best_value:.3f}")
    bar.close()
    return best_radii, history


def _progress(total: int, desc: str, enabled: bool):
    from tqdm.auto import tqdm
    return tqdm(total=total, desc=desc, disable=not enabled, dynamic_ncols=True)


def generate_swarm(env: swarm.SwarmEnv, num: int, min_rotation: float, seed: int, batch: int = 32,
                   max_candidates: int = 100_000, progress: bool = True) -> tuple[dict, dict]:
    """Simulate candidate zone-model episodes in parallel; keep those milling above the threshold."""
    rollout = jax.jit(jax.vmap(lambda k: swarm.rollout_expert(env, k)))
    kept: dict[str, list[np.ndarray]] = {}
    seeds_kept, tried, clipped = [], 0, []
    bar = _progress(num, "accepted episodes", progress)
    while len(seeds_kept) < num:
        if tried >= max_candidates:
            raise RuntimeError(f"only {len(seeds_kept)} of {num} episodes reached rotation {min_rotation} "
                               f"in {tried} candidates")
        candidate_seeds = np.arange(tried, tried + batch)
        keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.PRNGKey(seed), s))(jnp.asarray(candidate_seeds))
        traj = jax.device_get(rollout(keys))
        tried += batch
        time_avg = traj["rotation"].mean(axis=1)
        for i in np.flatnonzero(time_avg > min_rotation):
            if len(seeds_kept) == num:
                break
            seeds_kept.append(int(candidate_seeds[i]))
            clipped.append(float(traj["clipped"][i].mean()))
            for key in ("obs", "actions", "rewards", *SWARM_KEYS):
                kept.setdefault(key, []).append(np.asarray(traj[key][i], dtype=np.float32))
            bar.update(1)
        bar.set_postfix(tried=tried)
    bar.close()
    arrays = {k: np.stack(v) for k, v in kept.items()}
    stats = {"candidate_seeds": seeds_kept, "candidates_tried": tried,
             "acceptance_rate": len(seeds_kept) / tried,
             "clipped_action_fraction": float(np.mean(clipped)),
             "time_averaged_rotation": arrays["rotation"].mean(axis=1).tolist()}
    return arrays, stats


def make_swarm_demos(out: str, num: int = 50, min_rotation: float = 0.8, seed: int = 0, tune: bool = False,
                     generations: int = 20, env_options: dict | None = None, batch: int = 32,
                     progress: bool = True) -> str:
    """Library entry behind the CLI (also used by training when a demo file is missing)."""
    env = envs.make("swarm", **(env_options or {}))
    meta: dict[str, Any] = {"seed": seed, "min_rotation": min_rotation, "package_version": __version__}
    if tune:
        radii, history = tune_radii(env, jax.random.PRNGKey(seed + 1_000_003), generations=generations,
                                    progress=progress)
        env = dataclasses.replace(env, params=dataclasses.replace(
            env.params, repulsion_radius=float(radii[0]), orientation_width=float(radii[1]),
            attraction_width=float(radii[2])))
        meta["cma_es"] = {"radii": radii.tolist(), "history": history, "population": 32}
    start = time.time()
    arrays, stats = generate_swarm(env, num, min_rotation, seed, batch=batch, progress=progress)
    p = env.params
    meta.update(stats)
    meta["env"] = {"name": "swarm", **dataclasses.asdict(p)}
    meta["radii"] = {"repulsion": p.repulsion_radius, "orientation": p.repulsion_radius + p.orientation_width,
                     "attraction": p.repulsion_radius + p.orientation_width + p.attraction_width}
    meta["generation_seconds"] = time.time() - start
    save(out, arrays, meta)
    return out


def make_random_swarm_episodes(out: str, num: int, seed: int = 0, env_options: dict | None = None) -> str:
    """Episodes of uniformly random turns (`swarm.rollout_random`) in the demonstration format: the
    dispersed fish of an untrained policy, as `gcl.negatives` (RESULTS session 21)."""
    env = envs.make("swarm", **(env_options or {}))
    keys = jax.random.split(jax.random.PRNGKey(seed), num)
    traj = jax.device_get(jax.jit(jax.vmap(lambda k: swarm.rollout_random(env, k)))(keys))
    arrays = {k: np.asarray(v, np.float32) for k, v in traj.items()}
    meta = {"env": {"name": "swarm", **dataclasses.asdict(env.params)}, "seed": seed,
            "policy": "uniform random in the action box", "package_version": __version__}
    save(out, arrays, meta)
    return out


def record_from_run(run_dir: str, out: str, episodes: int, seed_index: int = 0, key: int = 0,
                    step: int | None = None, action_noise: float = 0.0) -> str:
    """Demonstrations from a trained policy's mean action (an expert made by RL), in the file
    format above; episodes that terminate early are padded and carry `lengths`. `step` takes the
    kept checkpoint of that environment step instead of the run's latest export (RL returns
    oscillate: the best checkpoint may not be the last). `action_noise` s > 0 adds N(0, s^2) half-widths
    of the box to every action (clipped): counter-examples from a noise-injected demonstrator (D-REX)."""
    from imarl_jax import evaluate
    if not action_noise >= 0:
        raise ConfigError(f"--action-noise must be >= 0 (half-widths of the action box), got {action_noise}")
    trainer, params, scaler, seeds, export = evaluate.load_policy(run_dir, seed_index, step)
    traj = jax.device_get(evaluate.rollout_policy(trainer, params, scaler, jax.random.PRNGKey(key), episodes,
                                                  record=True, action_noise=action_noise))
    alive = evaluate.alive_steps(traj["done"])
    lengths = alive.sum(axis=1).astype(np.int32)
    arrays = {"obs": np.asarray(traj["obs"], np.float32), "actions": np.asarray(traj["action"], np.float32),
              "rewards": np.where(alive[..., None], np.asarray(traj["reward"], np.float32), 0.0).astype(np.float32),
              "lengths": lengths}
    env = trainer.env
    if trainer.config.env.name == "swarm":
        positions, headings = np.asarray(traj["positions"], np.float32), np.asarray(traj["headings"], np.float32)
        arrays.update(positions=positions, headings=headings,
                      rotation=np.asarray(jax.vmap(swarm.rotation)(positions, headings), np.float32),
                      polarization=np.asarray(jax.vmap(swarm.polarization)(headings), np.float32))
    meta = {"env": {"name": trainer.config.env.name, **dataclasses.asdict(env.params)},
            "source_run": os.path.abspath(run_dir), "source_seed": seeds[seed_index],
            "source_env_steps": int(np.asarray(export["env_steps"])[seed_index]), "policy": "mean action",
            "action_noise": action_noise, "rollout_key": key, "returns": arrays["rewards"].mean(axis=2).sum(axis=1).tolist(),
            "package_version": __version__}
    save(out, arrays, meta)
    return out


def swarm_summary(demos: Demos, from_step: int = 0) -> dict:
    """Order parameters and school geometry (`swarm.ORDER_PARAMETERS`) of swarm episodes, and the
    fraction of action components on the box's bound (as `evaluate` reports it), each averaged
    over its steps from `from_step` on, then mean and spread over the episodes: tells a tight mill
    from a wide one of the same rotation (RESULTS session 13)."""
    if "positions" not in demos.extras:
        raise DemoFileError("not swarm episodes: no positions and headings recorded")
    steps = demos.obs.shape[1]
    if not 0 <= from_step < int(demos.lengths.min()):
        raise ConfigError(f"--from-step: {from_step} is out of range; must be in [0, {int(demos.lengths.min())})")
    per_step = jax.jit(lambda p, h: jax.lax.map(lambda ph: swarm.order_parameters(*ph), (p, h)))(
        jnp.asarray(demos.extras["positions"]), jnp.asarray(demos.extras["headings"]))  # {key: [K, T]}
    t = np.arange(steps)[None, :]
    mask = (t >= from_step) & (t < demos.lengths[:, None])
    out: dict[str, Any] = {"episodes": demos.num_episodes, "from_step": from_step}
    bound = math.radians(demos.meta.get("env", {}).get("max_turn_deg", swarm.SwarmParams().max_turn_deg))
    at_bound = (np.abs(demos.actions) >= np.float32(bound) * (1 - 1e-4)).mean(axis=(2, 3))  # [K, T]; float error
    for key, value in [(k, np.asarray(per_step[k])) for k in swarm.ORDER_PARAMETERS] + [("action_at_bound", at_bound)]:
        per_episode = (value * mask).sum(axis=1) / mask.sum(axis=1)
        out[key] = round(float(per_episode.mean()), 4)
        out[f"{key}_std"] = round(float(per_episode.std()), 4)
    return out


def _parse_env_sets(sets: Sequence[str]) -> dict:
    data = apply_overrides({}, sets)
    unknown = [k for k in data if k != "env"]
    if unknown:
        raise ConfigError(f"--set {unknown[0]}: the demos command takes only env.* overrides")
    env_options = dict(data.get("env", {}))
    env_options.pop("name", None)
    envs.make("swarm", **env_options)  # validates before any compile
    return env_options


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m imarl_jax.demos", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sw = sub.add_parser("swarm", help="zone-model demonstrations of the swarm")
    sw.add_argument("--num", type=int, default=50)
    sw.add_argument("--min-rotation", type=float, default=0.8)
    sw.add_argument("--seed", type=int, default=0)
    sw.add_argument("--out", default="data/swarm_milling.npz")
    sw.add_argument("--tune", action="store_true", help="tune the radii with CMA-ES first")
    sw.add_argument("--generations", type=int, default=20)
    sw.add_argument("--batch", type=int, default=32, help="candidate episodes simulated in parallel")
    sw.add_argument("--set", action="append", default=[], metavar="env.KEY=VALUE")
    sw.add_argument("--no-progress", action="store_true")
    fr = sub.add_parser("from-run", help="record demonstrations from a trained policy (its mean action)")
    fr.add_argument("--run", required=True)
    fr.add_argument("--seed", type=int, default=0, help="index of the seed within the run")
    fr.add_argument("--episodes", type=int, default=100)
    fr.add_argument("--out", required=True)
    fr.add_argument("--key", type=int, default=0, help="random key of the rollouts (resets, noise)")
    fr.add_argument("--action-noise", type=float, default=0.0, metavar="S",
                    help="add N(0, S^2) half-widths of the action box to every action (clipped): counter-examples "
                         "for gcl.negatives from a noise-injected demonstrator (default 0: the mean action)")
    fr.add_argument("--step", type=int, default=None, metavar="N",
                    help="record from the kept checkpoint of env step N (default: the light export)")
    ra = sub.add_parser("random", help="swarm episodes of uniformly random turns (counter-examples for gcl.negatives)")
    ra.add_argument("--num", type=int, default=20)
    ra.add_argument("--seed", type=int, default=0)
    ra.add_argument("--out", required=True)
    ra.add_argument("--set", action="append", default=[], metavar="env.KEY=VALUE")
    me = sub.add_parser("merge", help="one file with the episodes of several (same environment and shapes)")
    me.add_argument("files", nargs="+", metavar="FILE")
    me.add_argument("--out", required=True)
    sc = sub.add_parser("scale", help="swarm episodes with each school packed (scale < 1) or widened about its "
                                      "centre, observations recomputed (a probe of rewards, negatives)")
    sc.add_argument("file", metavar="FILE")
    sc.add_argument("--scale", type=float, required=True)
    sc.add_argument("--out", required=True)
    su = sub.add_parser("summary", help="swarm episodes of demonstration files: order parameters and geometry")
    su.add_argument("files", nargs="+", metavar="FILE")
    su.add_argument("--from-step", type=int, default=0, help="average over the steps from this one on")
    args = parser.parse_args(argv)
    if args.command == "summary":
        summaries = [{"file": path, **swarm_summary(load(path, env_name="swarm"), args.from_step)} for path in args.files]
        for summary in summaries:
            print(json.dumps(summary))
        return
    if args.command == "from-run":
        if args.episodes < 1:
            raise ConfigError("--episodes must be >= 1")
        path = record_from_run(args.run, args.out, args.episodes, args.seed, args.key, args.step,
                               args.action_noise)
        demos = load(path)
        print(json.dumps({"out": path, "episodes": demos.num_episodes,
                          "return_mean": float(np.mean(demos.meta["returns"])),
                          "length_mean": float(demos.lengths.mean())}))
        return
    if args.command == "scale":
        path = scale_swarm(args.file, args.out, args.scale)
        print(json.dumps({"out": path, "scale": args.scale, **swarm_summary(load(path, env_name="swarm"))}))
        return
    if args.command == "merge":
        path = merge(args.files, args.out)
        print(json.dumps({"out": path, "episodes": load(path).num_episodes}))
        return
    if args.command == "random":
        if args.num < 1:
            raise ConfigError("--num must be >= 1")
        path = make_random_swarm_episodes(args.out, args.num, args.seed, _parse_env_sets(args.set))
        print(json.dumps({"out": path, **swarm_summary(load(path, env_name="swarm"))}))
        return
    if args.num < 1 or args.batch < 1 or args.generations < 1:
        raise ConfigError("--num, --batch and --generations must be >= 1")
    if not 0.0 <= args.min_rotation < 1.0:
        raise ConfigError(f"--min-rotation: {args.min_rotation} is out of range; must be in [0, 1)")
    env_options = _parse_env_sets(args.set)
    path = make_swarm_demos(args.out, num=args.num, min_rotation=args.min_rotation, seed=args.seed,
                            tune=args.tune, generations=args.generations, env_options=env_options,
                            batch=args.batch, progress=not args.no_progress)
    demos = load(path, env_name="swarm")
    print(json.dumps({"out": path, "episodes": demos.num_episodes,
                      "acceptance_rate": round(demos.meta["acceptance_rate"], 4),
                      "mean_rotation": round(float(demos.extras["rotation"].mean()), 4),
                      "radii": demos.meta["radii"]}))


main = cli_main(main)

if __name__ == "__main__":
    main()
