"""Warm start: a run that goes on from another run's light export (`warm_start.from`, `.step`).

A full checkpoint carries replay and the background set (about 160 MB per Hopper seed, 1 GB per
swarm seed); the light export (a few hundred KB per seed) carries the rest of what learning needs:
policy and reward parameters with their Adam moments, the observation scaling, the ReF-ER state
and the counters. A warm start restores those into a fresh state, so that a run moves between
machines that cannot carry its checkpoint (a device lease of 30 minutes, a CPU session):

- environment steps and the policy and reward update counts go on from the export's: metrics,
  checkpoints and `train.total_steps` count on from there;
- replay starts empty and refills to `replay.start_size` with the restored policy before the
  policy updates resume (`Trainer.warm_start_iterations` shifts `learning_starts`);
- the background set is reseeded from the newest episodes in that replay and the demonstration
  controller refitted, as at a fresh GCL start; the reward warm-up (`gcl.warmup_steps`) and
  behaviour cloning (`gcl.bc_steps`) are skipped: policy and reward are trained already.
So it is not `--resume`'s exact continuation: replay and background set are younger. Exports
written before the Adam moments were exported restore the parameters with Adam afresh.

    python -m imarl_jax.train --config C --set warm_start.from=runs/A [--set warm_start.step=N]

A sweep's export holds its points' rows point-major (P points x S seeds; RUN/grid.json lists the
points); `warm_start.point=k` picks point k's rows (set the swept value itself with --set). A sweep
goes on from a sweep of the same grid points point by point.
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization, traverse_util

from envs.schema import ConfigError
from imarl_jax import checkpoint, networks
from imarl_jax.config import Config, load_run_config


def resolve(config: Config, grid: list[dict] | None = None) -> Config:
    """`config` with `warm_start.step` filled in (the source's latest export when unset) and the
    source checked, so that the saved config.yaml says where the run started (and a `--resume`
    needs neither the source nor its export). `grid`: this run's grid points, if a sweep."""
    w = config.warm_start
    if w.from_run is None:
        return config
    if not os.path.exists(os.path.join(w.from_run, "config.yaml")):
        raise ConfigError(f"warm_start.from: {w.from_run} is not a run directory (no config.yaml)")
    kept = sorted(set(checkpoint.export_steps(w.from_run)))
    step = w.step
    if step is None:
        if not kept and not os.path.exists(os.path.join(w.from_run, checkpoint.EXPORT)):
            raise ConfigError(f"warm_start.from: {w.from_run} has no light export (export.npz, exports/)")
        step = kept[-1] if kept else int(checkpoint.load_export(w.from_run)["meta"]["step"])
    elif step not in kept:
        raise ConfigError(f"warm_start.step: {w.from_run} has no export at step {step} "
                          f"(kept: {', '.join(map(str, kept)) or 'none'})")
    e = config.train.num_envs
    if step % e:
        raise ConfigError(f"warm_start.step: {step} is not a multiple of train.num_envs ({e})")
    points_here = len(grid or [{}])
    source_grid = _source_grid(w.from_run)
    points = len(source_grid or [{}])
    if points_here > 1:
        if w.point is not None:
            raise ConfigError(f"warm_start.point: this run is a sweep of {points_here} grid points, which go on from "
                              f"{w.from_run}'s points one by one; drop warm_start.point")
        if source_grid != grid:
            raise ConfigError(f"warm_start.from: this sweep's grid points {grid} are not those of {w.from_run} "
                              f"({source_grid or 'not a sweep'}); a sweep goes on from a sweep of the same points")
    elif points > 1 and w.point is None:
        raise ConfigError(f"warm_start.point: {w.from_run} is a sweep of {points} grid points; set warm_start.point "
                          f"to one of 0..{points - 1} ({w.from_run}/grid.json lists them)")
    if w.point is not None and w.point >= points:
        raise ConfigError(f"warm_start.point: {w.point} is out of range; {w.from_run} has {points} grid point(s) "
                          f"(0..{points - 1})")
    if step >= config.train.total_steps:
        raise ConfigError(f"warm_start.step: {step} is out of range; must be < train.total_steps "
                          f"({config.train.total_steps})")
    return dataclasses.replace(config, warm_start=dataclasses.replace(w, step=int(step)))


def _source_grid(run_dir: str) -> list[dict] | None:
    """The grid points of a sweep run (its `grid.json`, written by runner.run); None for a plain run."""
    path = os.path.join(run_dir, "grid.json")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)["points"]


def check_grid(trainer) -> None:
    """The start must fall on a block boundary of this config's program (amortised events do)."""
    step, e, b = trainer.config.warm_start.step, trainer.config.train.num_envs, trainer.block_length
    if (step // e) % b:
        raise ConfigError(f"warm_start.step: {step} is not on this config's block grid (a multiple of {b * e} "
                          "environment steps: replay.refresh_every, gcl.reward_every and train.num_envs set it)")


def _rows(tree, rows: list[int]):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)[rows]), tree)


def _restore(target, source, what: str, run: str, absorbing_input: bool = False):
    """`source` (a nested dict of seed-batched arrays) into the structure of `target`, shapes checked.
    `absorbing_input`: a reward without `gcl.absorbing` goes into one with it, its first kernel
    given a zero row for the absorbing flag (the same reward on every state; Adam's moments 0 there)."""
    flat_t = traverse_util.flatten_dict(serialization.to_state_dict(target), sep="/")
    flat_s = traverse_util.flatten_dict(source, sep="/")
    shapes = lambda f: {k: tuple(np.shape(v)) for k, v in f.items()}  # noqa: E731
    if absorbing_input:
        def extend(key, value):
            if key not in flat_t:
                return value
            want, have = tuple(np.shape(flat_t[key])), tuple(np.shape(value))
            if len(want) == len(have) >= 2 and want[-2] == have[-2] + 1 and want[:-2] + want[-1:] == have[:-2] + have[-1:]:
                return np.pad(np.asarray(value), [(0, 0)] * (len(have) - 2) + [(0, 1), (0, 0)])
            return value
        flat_s = {k: extend(k, v) for k, v in flat_s.items()}
    flat_s = networks.fold_biases(flat_s, {k: np.shape(v) for k, v in flat_t.items()})  # networks.folded_bias
    if shapes(flat_t) != shapes(flat_s):
        raise ConfigError(f"warm_start.from: the {what} of {run} do not fit this config (networks.* and the "
                          "environment must match the source run's)")
    cast = {k: jnp.asarray(flat_s[k], dtype=jnp.asarray(v).dtype) for k, v in flat_t.items()}
    return serialization.from_state_dict(target, traverse_util.unflatten_dict(cast, sep="/"))


def apply(trainer, states, seeds: list[int], echo=print, points: int = 1):
    """Seed-batched fresh `states` of `seeds` with the export's learning state put in (row by seed;
    with `points` > 1, a sweep's point-major batch, point by point from the source's same points)."""
    w = trainer.config.warm_start
    export = checkpoint.load_export(w.from_run, w.step)
    source_seeds = [int(s) for s in export["meta"]["seeds"]]
    per_point = source_seeds[:len(source_seeds) // len(_source_grid(w.from_run) or [{}])]
    missing = [s for s in seeds if s not in per_point]
    if missing:
        raise ConfigError(f"warm_start.from: seeds {missing} are not in {w.from_run} (its seeds: {per_point}; "
                          "set train.seed / --seeds to a subset)")
    per_point_here = len(seeds) // points
    rows = [((w.point or 0) if points == 1 else i // per_point_here) * len(per_point) + per_point.index(s)
            for i, s in enumerate(seeds)]
    run = f"{w.from_run}@{w.step}" + (f" point {w.point}" if w.point is not None else "")
    pick = lambda key: _rows(export[key], rows)  # noqa: E731
    policy = _restore(states.policy_params, pick("policy_params"), "policy parameters", run)
    refer = states.refer.replace(beta=pick("beta").astype(jnp.float32),
                                 num_updates=pick("policy_updates").astype(jnp.int32))
    fresh = []
    if "policy_opt" in export:
        policy_opt = _restore(states.policy_opt, pick("policy_opt"), "policy optimiser state", run)
        refer = refer.replace(learning_rate=pick("refer")["learning_rate"], cutoff=pick("refer")["cutoff"])
    else:
        policy_opt, fresh = states.policy_opt, ["policy"]
    scaler = pick("scaler")
    states = states.replace(
        policy_params=policy, policy_opt=policy_opt, refer=refer,
        scaler=states.scaler.replace(mean=scaler["mean"], std=scaler["std"], fitted=scaler["fitted"]),
        env_steps=jnp.full_like(states.env_steps, w.step),
        # a key stream of its own, not a repeat of the source's first steps
        key=jax.vmap(jax.random.fold_in, in_axes=(0, None))(states.key, w.step))
    if states.gcl is not None:
        if "reward_params" not in export:
            raise ConfigError(f"warm_start.from: {w.from_run} learned no reward (gcl.enabled: false there); "
                              "warm-start an IRL run from an IRL run")
        source_config = load_run_config(w.from_run)
        extend = trainer.config.gcl.absorbing and not source_config.gcl.absorbing
        if extend:
            echo(f"warm_start: {run} has no absorbing state (gcl.absorbing); its reward is extended with a zero "
                 "weight on the absorbing flag")
        g = states.gcl.replace(params=_restore(states.gcl.params, pick("reward_params"), "reward parameters", run,
                                               extend),
                               num_updates=pick("reward_updates").astype(jnp.int32))
        if "reward_opt" in export:
            g = g.replace(opt_state=_restore(states.gcl.opt_state, pick("reward_opt"), "reward optimiser state", run,
                                             extend))
        else:
            fresh.append("reward")
        states = states.replace(gcl=g)
    if fresh:
        echo(f"warm_start: {run} has no Adam moments for the {' and '.join(fresh)} (an export from before they were "
             "exported); Adam starts afresh there")
    return states
