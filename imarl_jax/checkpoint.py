"""Full-state orbax checkpoints of a run directory, and restoring them for analysis or resume.

    config, state, seeds = restore("runs/NAME")            # latest step
    config, state, seeds = restore("runs/NAME", step=...)  # a given env step

Checkpoints live in `run_dir/checkpoints/<env_steps>`; orbax writes each into a temporary
directory and renames it when complete, so an interrupted save never replaces a good one. The
state of an S-seed run has a leading seed axis on every leaf.

Beside each checkpoint goes a light export, `run_dir/export.npz` (a few MB: policy and reward
parameters with their Adam moments, observation scaling, ReF-ER state, controller, counters; no
replay), which is what analysis, reward transfer, evaluation and a warm start on another machine
need:

    export = load_export("runs/NAME")    # dict of numpy arrays with a leading seed axis + "meta"

Each checkpoint's export is also kept as `run_dir/exports/<env_steps>.npz` (never pruned), so
`load_export(run_dir, step)` reads any checkpoint's parameters without the checkpoint itself.
"""

from __future__ import annotations

import json
import os
import shutil

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import serialization, traverse_util

from imarl_jax import networks
from imarl_jax.config import load_run_config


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


def _storable(tree):
    """Orbax refuses zero-size arrays (MJX data has several, e.g. `act` of a model without
    activations); they hold no data, so a one-element stand-in is stored in their place."""
    return jax.tree_util.tree_map(lambda x: np.zeros((1,), x.dtype) if x.size == 0 else x, tree)


def save(run_dir: str, state, step: int, keep: int = 3) -> str:
    path = os.path.join(_dir(run_dir), str(step))
    if os.path.exists(path):
        shutil.rmtree(path)
    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save(path, _storable(state))
    checkpointer.wait_until_finished()
    for old in steps(run_dir)[:-keep]:
        shutil.rmtree(os.path.join(_dir(run_dir), str(old)), ignore_errors=True)
    return path


def _abstract(tree):
    """Shapes and dtypes of `tree` placed on this process's default device (a GPU run restores
    on a CPU)."""
    sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    shape = lambda x: (1,) if x.size == 0 else x.shape  # noqa: E731 (see _storable)
    return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(shape(x), x.dtype, sharding=sharding), tree)


def restore(run_dir: str, step: int | None = None, trainer=None):
    """Return (config, training state, seeds) of a run directory."""
    from envs.schema import ConfigError
    from imarl_jax import train

    config = load_run_config(run_dir)
    with open(os.path.join(run_dir, "seeds.json")) as f:
        seeds = json.load(f)
    step = latest_step(run_dir) if step is None else step
    if step is None or not os.path.isdir(os.path.join(_dir(run_dir), str(step))):
        kept = ", ".join(map(str, steps(run_dir))) or "none"
        raise ConfigError(f"{run_dir}: no checkpoint" + (f" at step {step} (kept: {kept})" if step is not None else ""))
    trainer = trainer or train.make_train(config)
    keys = np.stack([np.asarray(jax.random.PRNGKey(s)) for s in seeds])
    shapes = jax.eval_shape(jax.vmap(trainer.init), keys)
    return config, restore_tree(os.path.join(_dir(run_dir), str(step)), shapes), seeds


def restore_tree(path: str, shapes):
    """A tree saved by `save` at `path`, given its shapes (zero-size leaves come back as zeros)."""
    try:
        tree = ocp.StandardCheckpointer().restore(path, _abstract(shapes))
    except ValueError as error:
        if "tree structures do not match" not in str(error):
            raise
        # A checkpoint written before an optional field (default None, so no leaves) joined the
        # state, e.g. `GCLState.negative_controller`: restore it raw and place its leaves by path.
        tree = _restore_by_path(path, shapes, error)
    return jax.tree_util.tree_map(lambda x, s: jax.numpy.zeros(s.shape, s.dtype) if s.size == 0 else x, tree, shapes)


# Running sums added to the state after checkpoints were written: such a checkpoint restores
# them as zeros (only the episodes in flight at the checkpoint lose their part; nothing learned;
# the reward statistics are summed per log interval, which checkpoints close).
_NEWER_SUMS = {"learned", "learned_returns", "background_share"}


def _restore_by_path(path: str, shapes, error: Exception):
    raw = ocp.StandardCheckpointer().restore(path)
    device = jax.devices()[0]

    def lookup(key_path, shape):
        node = raw
        for key in key_path:
            name = getattr(key, "name", getattr(key, "key", getattr(key, "idx", None)))
            if isinstance(node, dict) and name in _PACKED_REPLAY and name not in node and "obs" in node:
                node = _packed_replay(node, name)
            elif isinstance(node, dict):
                node = node[name] if name in node else node.get(str(name))   # orbax may store int keys as str
            elif isinstance(node, (list, tuple)) and isinstance(name, int) and name < len(node):
                node = node[name]
            else:
                node = None
            if node is None:
                last = key_path[-1] if key_path else None   # a dataclass field (.name) or a dict key (.key)
                if getattr(last, "name", getattr(last, "key", None)) in _NEWER_SUMS:
                    return jax.device_put(np.zeros(shape.shape, shape.dtype), device)
                raise error
        if tuple(np.shape(node)) != tuple(shape.shape if shape.size else (1,)):
            raise error
        return jax.device_put(np.asarray(node, shape.dtype), device)

    return jax.tree_util.tree_map_with_path(lookup, shapes)


# Replay as written before session 50, one array per field: its packed arrays are built from them.
_PACKED_REPLAY = {
    "steps": ("obs", "action", "mu_mean", "mu_std"),
    "visits": ("value", "vtbc", "rho", "far", "reward", "pi_mean", "pi_std"),
    "ends": ("terminated", "truncated", "final_slot", "episode_step")}


def _packed_replay(old: dict, name: str) -> np.ndarray:
    if name == "ends":
        return np.stack([np.asarray(old[k]).astype(np.int32) for k in _PACKED_REPLAY[name]], axis=-1)
    agent_axis = np.ndim(old["obs"]) - 1   # [.., R, E, N, D]: per-(t, agent) scalars get a last axis
    columns = [np.asarray(old[k], np.float32) for k in _PACKED_REPLAY[name]]
    return np.concatenate([c[..., None] if c.ndim == agent_axis else c for c in columns], axis=-1)


# ----------------------------------------------------------------------------- light export

EXPORT = "export.npz"
EXPORTS = "exports"


def light_tree(state) -> dict:
    """The parts of a (seed-batched) training state that analysis needs, as a nested dict."""
    tree = {"policy_params": state.policy_params,
            "scaler": {"mean": state.scaler.mean, "std": state.scaler.std, "fitted": state.scaler.fitted},
            "env_steps": state.env_steps, "policy_updates": state.refer.num_updates, "beta": state.refer.beta,
            # Adam's moments and the rest of ReF-ER's state: what a warm start needs (warm_start.py)
            "policy_opt": serialization.to_state_dict(state.policy_opt),
            "refer": {"learning_rate": state.refer.learning_rate, "cutoff": state.refer.cutoff}}
    if state.gcl is not None:
        tree["reward_params"] = state.gcl.params
        tree["reward_opt"] = serialization.to_state_dict(state.gcl.opt_state)
        tree["controller"] = {"weights": state.gcl.controller.weights, "std": state.gcl.controller.std}
        tree["reward_updates"] = state.gcl.num_updates
    return tree


def _export_dir(run_dir: str) -> str:
    return os.path.join(run_dir, EXPORTS)


def export_steps(run_dir: str) -> list[int]:
    """Steps of the light exports: the per-checkpoint ones (`run_dir/exports/<step>.npz`) and the
    latest (`export.npz`), which a copy of a run may hold alone (exports/ left behind)."""
    path = _export_dir(run_dir)
    found = set()
    if os.path.isdir(path):
        found = {int(name[:-4]) for name in os.listdir(path) if name.endswith(".npz") and name[:-4].isdigit()}
    latest = _latest_export_step(run_dir)
    return sorted(found if latest is None else found | {latest})


def _latest_export_step(run_dir: str) -> int | None:
    """Step of `run_dir/export.npz` (its meta only is read), or None without one."""
    path = os.path.join(run_dir, EXPORT)
    if not os.path.exists(path):
        return None
    with np.load(path, allow_pickle=False) as f:
        return int(json.loads(str(f["meta"]))["step"])


def _write_npz(path: str, arrays: dict) -> None:
    tmp = path + ".tmp.npz"  # a crash mid-write never leaves a truncated export under the real name
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def save_export(run_dir: str, state, step: int, seeds) -> str:
    """Write the light export of `state` as `export.npz` (the latest) and `exports/<step>.npz`.
    The per-step copies are never pruned (a few hundred KB each): a run brought back without its
    checkpoints still evaluates, selects and analyses every checkpoint (`RUN@STEP`, `--step`)."""
    flat = traverse_util.flatten_dict(jax.device_get(light_tree(state)), sep="/")
    arrays = {"meta": np.array(json.dumps({"step": int(step), "seeds": list(seeds)})),
              **{k: np.asarray(v) for k, v in flat.items()}}
    os.makedirs(_export_dir(run_dir), exist_ok=True)
    per_step = os.path.join(_export_dir(run_dir), f"{int(step)}.npz")
    _write_npz(per_step, arrays)
    path = os.path.join(run_dir, EXPORT)
    shutil.copyfile(per_step, path + ".tmp.npz")  # the same bytes, serialised once
    os.replace(path + ".tmp.npz", path)
    return path


def _read_export(path: str) -> dict:
    with np.load(path, allow_pickle=False) as f:
        data = {k: f[k] for k in f.files}
    meta = json.loads(str(data.pop("meta")))
    tree = traverse_util.unflatten_dict(data, sep="/")
    tree["meta"] = meta
    return tree


def load_export(run_dir: str, step: int | None = None) -> dict:
    """Nested dict of the light export (leading seed axis). Reads `export.npz`, or with `step`
    `exports/<step>.npz` (or `export.npz` if it is that step's); where that export is missing (runs from before per-step exports) the
    full checkpoint is restored and reduced instead."""
    from envs.schema import ConfigError
    path = os.path.join(run_dir, EXPORT) if step is None else os.path.join(_export_dir(run_dir), f"{int(step)}.npz")
    if step is not None and not os.path.exists(path) and _latest_export_step(run_dir) == int(step):
        path = os.path.join(run_dir, EXPORT)  # the latest export stands for its own step
    if os.path.exists(path):
        return _read_export(path)
    if step is not None and not os.path.isdir(os.path.join(_dir(run_dir), str(step))):
        kept = ", ".join(map(str, sorted(set(steps(run_dir)) | set(export_steps(run_dir))))) or "none"
        raise ConfigError(f"{run_dir}: no checkpoint at step {step} (kept: {kept})")
    if latest_step(run_dir) is None:
        raise ConfigError(f"{run_dir}: neither {EXPORT} nor a checkpoint")
    _, state, seeds = restore(run_dir, step)
    tree = jax.device_get(light_tree(state))
    tree["meta"] = {"step": int(np.asarray(state.env_steps)[0]), "seeds": seeds}
    return tree


def load_frozen_reward(run_dir: str, seed_index: int = 0, step: int | None = None, env=None):
    """The learned reward of seed `seed_index` of a run, as a `gcl.LearnedReward`."""
    source, export = load_source(run_dir, seed_index, step, env)
    return frozen_reward(source, export, seed_index)


def load_source(run_dir: str, seed_index: int = 0, step: int | None = None, env=None):
    """(config, light export) of a run that learned a reward, checked for `reward.from`: read once,
    for the frozen reward and, with `reward.init_policy`, the starting policy."""
    from envs.schema import ConfigError

    config_path = os.path.join(run_dir, "config.yaml")
    if not os.path.exists(config_path):
        raise ConfigError(f"reward.from: {run_dir} is not a run directory (no config.yaml)")
    source = load_run_config(config_path)
    if not source.gcl.enabled:
        raise ConfigError(f"reward.from: {run_dir} did not learn a reward (gcl.enabled is false)")
    export = load_export(run_dir, step)
    seeds = export["meta"]["seeds"]
    if not 0 <= seed_index < len(seeds):
        raise ConfigError(f"reward.seed: {seed_index} is out of range; {run_dir} has {len(seeds)} seeds")
    if env is not None and env.obs_dim != source.env.make().obs_dim:
        raise ConfigError(f"reward.from: {run_dir} learned a reward of {source.env.make().obs_dim}-dim observations, "
                          f"this environment has {env.obs_dim}")
    return source, export


def _seed_of(export: dict, tree_key: str, seed_index: int):
    return jax.tree_util.tree_map(lambda x: jax.numpy.asarray(np.asarray(x)[seed_index]), export[tree_key])


def frozen_reward(source, export: dict, seed_index: int):
    """`gcl.LearnedReward` of seed `seed_index` from `load_source`'s config and export."""
    from imarl_jax import gcl, train

    scaler = _seed_of(export, "scaler", seed_index)
    return gcl.LearnedReward(params=_seed_of(export, "reward_params", seed_index),
                              mean=scaler["mean"], std=scaler["std"],
                              network=train.make_reward_network(source),
                              state_action=source.gcl.reward_input == "state_action")


def initial_policy(export: dict, seed_index: int, network, obs_dim: int, run_dir: str):
    """(policy params, observation mean, std) of seed `seed_index` from `load_source`'s export,
    checked against the `network` that will use them (reward.init_policy)."""
    from envs.schema import ConfigError

    params = _seed_of(export, "policy_params", seed_index)
    expected = jax.eval_shape(network.init, jax.random.PRNGKey(0), jax.ShapeDtypeStruct((1, obs_dim), np.float32))
    shapes = lambda tree: {k: tuple(v.shape) for k, v in traverse_util.flatten_dict(tree, sep="/").items()}  # noqa: E731
    params = traverse_util.unflatten_dict(networks.fold_biases(traverse_util.flatten_dict(params, sep="/"),
                                                               shapes(expected)), sep="/")  # networks.folded_bias
    if shapes(params) != shapes(expected):
        raise ConfigError(f"reward.init_policy: the policy of {run_dir} has other networks than this config "
                          "(networks.* must match)")
    scaler = _seed_of(export, "scaler", seed_index)
    return params, scaler["mean"], scaler["std"]
