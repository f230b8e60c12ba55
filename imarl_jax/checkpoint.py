"""Full-state orbax checkpoints of a run directory, and restoring them for analysis or resume.

    config, state, seeds = restore("runs/NAME")            # latest step
    config, state, seeds = restore("runs/NAME", step=...)  # a given env step

Checkpoints live in `run_dir/checkpoints/<env_steps>`; orbax writes each into a temporary
directory and renames it when complete, so an interrupted save never replaces a good one. The
state of an S-seed run has a leading seed axis on every leaf.
"""

from __future__ import annotations

import json
import os
import shutil

import jax
import numpy as np
import orbax.checkpoint as ocp

from imarl_jax.config import load_config


def _dir(run_dir: str) -> str:
    return os.path.join(os.path.abspath(run_dir), "checkpoints")


def steps(run_dir: str) -> list[int]:
    path = _dir(run_dir)
    if not os.path.isdir(path):
        return []
    return sorted(int(name) for name in os.listdir(path) if name.isdigit())


def latest_step(run_dir: str) -> int | None:
    found = steps(run_dir)
    return found[-1] if found else None


def save(run_dir: str, state, step: int, keep: int = 3) -> str:
    path = os.path.join(_dir(run_dir), str(step))
    if os.path.exists(path):
        shutil.rmtree(path)
    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save(path, state)
    checkpointer.wait_until_finished()
    for old in steps(run_dir)[:-keep]:
        shutil.rmtree(os.path.join(_dir(run_dir), str(old)), ignore_errors=True)
    return path


def _abstract(tree):
    """Shapes and dtypes of `tree` placed on this process's default device (a GPU run restores
    on a CPU)."""
    sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), tree)


def restore(run_dir: str, step: int | None = None, trainer=None):
    """Return (config, training state, seeds) of a run directory."""
    from envs.schema import ConfigError
    from imarl_jax import train

    config = load_config(os.path.join(run_dir, "config.yaml"))
    with open(os.path.join(run_dir, "seeds.json")) as f:
        seeds = json.load(f)
    step = latest_step(run_dir) if step is None else step
    if step is None or not os.path.isdir(os.path.join(_dir(run_dir), str(step))):
        raise ConfigError(f"{run_dir}: no checkpoint" + (f" at step {step}" if step is not None else ""))
    trainer = trainer or train.make_train(config)
    keys = np.stack([np.asarray(jax.random.PRNGKey(s)) for s in seeds])
    shapes = jax.eval_shape(jax.vmap(trainer.init), keys)
    state = ocp.StandardCheckpointer().restore(os.path.join(_dir(run_dir), str(step)), _abstract(shapes))
    return config, state, seeds
