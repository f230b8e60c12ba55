"""Roll out a trained policy's mean action and summarise the environment return.

    python -m imarl_jax.evaluate --run runs/NAME [--seed i | --all-seeds] [--episodes K] [--sample]
                                 [--step N] [--gymnasium Hopper-v4] [--set env.KEY=VALUE ...]

Prints one JSON object (one per seed with --all-seeds): mean and spread of the environment return
over K episodes and, on the swarm, the time-averaged rotation and polarization of each episode.
A policy trained on a learned reward (an IRL run's own, per seed, or a frozen `reward.from`) also
gets its return under that reward (`learned_return_mean`, per agent-trajectory, as
`imarl_jax.reward` reports it): it ranks policies by what they were trained to earn, without the
environment's reward, e.g. a continued IRL policy against a fresh one on the same frozen reward.
Reads the run's light export (`export.npz`), so a run trained on a GPU is evaluated anywhere;
`--step N` evaluates the checkpoint of step N instead (its light export `exports/N.npz`, which
is kept for every checkpoint, or the full checkpoint where a run predates those).
With `--gymnasium ID` the episodes run in Gymnasium's own CPU environment instead of MJX (the
referee: what was learned in MJX must hold in the standard simulator). `--set` changes the
environment only (`env.*`): e.g. `env.solver_iterations=16` (what a cheaper MJX solver does to a
trained policy's return) or `env.num_fish=50` on the swarm (the same policy in a larger school).
`--sample` draws the actions from the policy, as in training, instead of taking its mean: a
policy can rely on its noise, and the two returns then differ.
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs import swarm
from imarl_jax import distributions, vracer
from imarl_jax.config import cli_main


def rollout_policy(trainer, params, scaler, key: jax.Array, num_episodes: int, record: bool = False,
                   sample: bool = False, action_noise: float = 0.0):
    """K episodes in parallel with the policy mean (with `sample`, actions drawn from the policy;
    with `action_noise` s > 0, the action plus N(0, s^2) per component in units of the box's
    half-width, clipped to the box); returns per-step arrays [K, T, ...]."""
    return jax.jit(make_rollout(trainer, num_episodes, record, sample, action_noise))(params, scaler, key)


def make_rollout(trainer, num_episodes: int, record: bool = False, sample: bool = False, action_noise: float = 0.0):
    """The pure `rollout(params, scaler, key, learned=None)` behind `rollout_policy`: vmap it over
    stacked params and scalers to roll out several seeds in one program. With a `gcl.LearnedReward`
    the steps also carry its per-agent `learned_reward`."""
    env = trainer.env

    def rollout(params, scaler, key, learned=None):
        def episode(k):
            k_reset, k_run = jax.random.split(k)
            state, obs = env.reset(k_reset)

            def step(carry, kk):
                state, obs = carry
                action, std = _act(trainer, params, scaler, obs, jax.random.fold_in(kk, 1), sample)  # kk stays the env's
                if action_noise:  # static: without it the rollout is the one of earlier runs
                    action = _perturb(trainer.policy, action, jax.random.fold_in(kk, 2), action_noise)
                new, new_obs, reward, terminated, truncated, info = env.step(state, action, kk)
                out = {"reward": reward, "done": jnp.any(terminated | truncated), **info,
                       **_action_diagnostics(trainer, action, std)}
                if learned is not None:
                    out["learned_reward"] = learned(obs, action)  # raw observations, as it was learned on
                    absorbing = learned.absorbing_reward(obs[0], action[0])
                    if absorbing is not None:  # what each step after a termination earns
                        out["learned_absorbing"] = absorbing
                if record:
                    out.update(obs=obs, action=action, positions=getattr(state, "positions", obs),
                               headings=getattr(state, "headings", obs))
                return (new, new_obs), out

            _, traj = jax.lax.scan(step, (state, obs), jax.random.split(k_run, env.episode_length))
            return traj

        return jax.vmap(episode)(jax.random.split(key, num_episodes))

    return rollout


def _act(trainer, params, scaler, obs, key, sample: bool):
    """(action, policy std) for the observations."""
    _, mean, std = trainer.network.apply(params, scaler.apply(obs))
    p = trainer.policy
    if sample:
        return distributions.sample(p.kind, key, mean, std, p.low, p.high), std
    return distributions.mode(p.kind, mean, p.low, p.high), std


def _perturb(policy, action, key, scale: float):
    """The action plus N(0, scale^2) noise in half-widths of the box, clipped to the box: the
    noise-injected demonstrator of D-REX (Brown et al., 2019), whose episodes are worse than
    the demonstrations without anyone judging them (counter-examples for `gcl.negatives`)."""
    half_width = (policy.high - policy.low) / 2   # a clipped normal around the action
    return distributions.sample("clipped_normal", key, action, scale * half_width * jnp.ones_like(action),
                                policy.low, policy.high)


def _action_diagnostics(trainer, action, std) -> dict:
    """Per step: the fraction of action components on a bound of the box, and the policy std in
    units of the box's half-width (averaged over agents and dimensions). A policy whose std is
    several half-widths acts almost bang-bang, whatever its mean (RESULTS, session 14)."""
    p = trainer.policy
    at_bound = (action <= p.low) | (action >= p.high)
    return {"action_at_bound": jnp.mean(at_bound.astype(jnp.float32)),
            "policy_std": jnp.mean(vracer.std_in_half_widths(p, std))}


ACTION_DIAGNOSTICS = ("action_at_bound", "policy_std")


def alive_steps(done) -> np.ndarray:
    """[K, T] bool: the steps up to and including each episode's first done (the later ones of a
    fixed-length rollout do not count)."""
    done = np.asarray(done)
    return np.cumsum(done, axis=1) - done == 0


def seed_count(run_dir: str, step: int | None = None) -> int:
    """Seeds of a run, from `seeds.json` (no restore of a full checkpoint just to count them)."""
    from imarl_jax import checkpoint
    seeds_file = os.path.join(run_dir, "seeds.json")
    if os.path.exists(seeds_file):
        with open(seeds_file) as f:
            return len(json.load(f))
    return len(checkpoint.load_export(run_dir, step)["meta"]["seeds"])


def summarise(traj: dict) -> dict:
    reward = np.asarray(traj["reward"])                     # [K, T, N]
    alive = alive_steps(traj["done"])
    returns = (reward.mean(axis=-1) * alive).sum(axis=1)
    out = {"episodes": int(reward.shape[0]), "return_mean": float(returns.mean()),
           "return_std": float(returns.std()), "returns": returns.tolist(),
           "length_mean": float(alive.sum(axis=1).mean()), "lengths": alive.sum(axis=1).tolist()}
    for key in swarm.ORDER_PARAMETERS + ACTION_DIAGNOSTICS:  # order parameters: swarm rollouts only
        if key in traj:
            per_episode = (np.asarray(traj[key]) * alive).sum(axis=1) / alive.sum(axis=1)
            out[key] = per_episode.tolist()
            out[f"{key}_mean"] = float(per_episode.mean())
    if "learned_reward" in traj:  # [K, T, N]: the per-agent return, averaged over agents
        learned = (np.asarray(traj["learned_reward"]) * alive[..., None]).sum(axis=1).mean(axis=-1)
        if "learned_absorbing" in traj:  # a terminated episode goes on to T in the absorbing state
            learned = learned + np.asarray(traj["learned_absorbing"])[:, 0] * (alive.shape[1] - alive.sum(axis=1))
        out["learned_return_mean"] = float(learned.mean())
        out["learned_return_std"] = float(learned.std())
        out["learned_returns"] = learned.tolist()
    return out


def load_policy(run_dir: str, seed_index: int = 0, step: int | None = None, env_overrides: Sequence[str] = ()):
    """(trainer, policy params, scaler, seeds, export) of one seed, from the light export;
    `env_overrides` ("env.KEY=VALUE") change the environment the trainer builds."""
    trainer, params, scaler, seeds, export = load_policies(run_dir, [seed_index], step, env_overrides)
    first = lambda x: x[0]  # noqa: E731
    return trainer, jax.tree_util.tree_map(first, params), jax.tree_util.tree_map(first, scaler), seeds, export


def load_policies(run_dir: str, seed_indices: Sequence[int], step: int | None = None,
                  env_overrides: Sequence[str] = ()):
    """As `load_policy`, for several seeds: params and scaler stacked on a leading axis in the
    order of `seed_indices`."""
    from envs.schema import ConfigError
    from imarl_jax import checkpoint, train
    from imarl_jax.config import load_run_config

    for item in env_overrides:
        if not item.startswith("env."):
            raise ConfigError(f"--set {item}: evaluate only changes the environment (env.KEY=VALUE)")
    config = load_run_config(run_dir, env_overrides)
    export = checkpoint.load_export(run_dir, step)
    seeds = export["meta"]["seeds"]
    for i in seed_indices:
        if not 0 <= i < len(seeds):
            raise ConfigError(f"--seed: {i} is out of range; the run has seeds 0..{len(seeds) - 1}")
    trainer = train.make_train(config, load_data=False)
    index = np.asarray(seed_indices, dtype=np.int64)
    pick = lambda x: jnp.asarray(np.asarray(x)[index])  # noqa: E731
    params = jax.tree_util.tree_map(pick, export["policy_params"])
    s = export["scaler"]
    scaler = train.Scaler(mean=pick(s["mean"]), std=pick(s["std"]), fitted=pick(s["fitted"]))
    return trainer, params, scaler, seeds, export


def learned_reward_of(run_dir: str, trainer, export: dict, seed_indices: Sequence[int]):
    """(reward, per_seed): the learned reward the run's policies trained on. An IRL run's own
    (stacked like `load_policies`' params, per_seed True) or its frozen `reward.from` (one for
    every seed); (None, False) for a run on the environment's reward, or when the `reward.from`
    run is not on this machine (a note on stderr)."""
    import sys

    from imarl_jax import checkpoint

    config = trainer.config
    if config.gcl.enabled:
        models = [checkpoint.frozen_reward(config, export, i) for i in seed_indices]
        return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *models), True
    r = config.reward
    if r.from_run is None:
        return None, False
    if not os.path.exists(os.path.join(r.from_run, "config.yaml")):
        print(f"evaluate: {run_dir} trained on the reward of {r.from_run}, which is not here: "
              "no learned_return", file=sys.stderr)
        return None, False
    return checkpoint.load_frozen_reward(r.from_run, r.seed, r.step, env=trainer.env), False


def batch_label(run_dir: str, index: int) -> dict:
    """{"point": p, "grid": {key: value}} of batch element `index` of a sweep's run directory (its
    batch axis is grid point x seed, point-major, as `grid.json` records); {} for a plain run."""
    path = os.path.join(run_dir, "grid.json")
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        grid = json.load(f)
    point = index // len(grid["seeds"])
    return {"point": point, "grid": grid["points"][point]}


def evaluate_run(run_dir: str, seed_index: int = 0, episodes: int = 10, key: int = 12345,
                 env_overrides: Sequence[str] = (), sample: bool = False, step: int | None = None) -> dict:
    return evaluate_seeds(run_dir, [seed_index], episodes, key, env_overrides, sample, step)[0]


def evaluate_seeds(run_dir: str, seed_indices: Sequence[int], episodes: int = 10, key: int = 12345,
                   env_overrides: Sequence[str] = (), sample: bool = False, step: int | None = None) -> list[dict]:
    """`evaluate_run` of several seeds in one compiled program (vmapped over the seeds; each seed
    sees the same episode keys, as separate calls would): one compile instead of one per seed,
    which dominated evaluation on a GPU (session 22: 50 fish took longer than training)."""
    trainer, params, scaler, seeds, export = load_policies(run_dir, seed_indices, step, env_overrides=env_overrides)
    reward, per_seed = learned_reward_of(run_dir, trainer, export, seed_indices)
    rollout = jax.vmap(make_rollout(trainer, episodes, sample=sample), in_axes=(0, 0, None, 0 if per_seed else None))
    trajs = jax.device_get(jax.jit(rollout)(params, scaler, jax.random.PRNGKey(key), reward))
    reports = []
    for j, i in enumerate(seed_indices):
        out = {"run": run_dir, "seed": seeds[i], **batch_label(run_dir, i),
               "env_steps": int(np.asarray(export["env_steps"])[i]), "policy": "sample" if sample else "mean"}
        if env_overrides:
            out["env_overrides"] = list(env_overrides)
        out.update(summarise(jax.tree_util.tree_map(lambda x: x[j], trajs)))
        reports.append(out)
    return reports


def evaluate_in_gymnasium(run_dir: str, gym_id: str, seed_index: int = 0, episodes: int = 10, key: int = 12345,
                          sample: bool = False, step: int | None = None) -> dict:
    from envs.schema import ConfigError
    from imarl_jax import referee

    trainer, params, scaler, seeds, export = load_policy(run_dir, seed_index, step)
    expected = referee.GYMNASIUM_IDS.get(trainer.env.name)
    if expected != gym_id:
        raise ConfigError(f"--gymnasium: {gym_id} does not match the run's environment {trainer.env.name!r}"
                          + (f" (use {expected})" if expected else " (not a MuJoCo task)"))

    act = jax.jit(lambda obs, k: _act(trainer, params, scaler, obs[None].astype(jnp.float32), k, sample)[0][0])
    base, steps = jax.random.PRNGKey(key), iter(range(1 << 62))
    returns, lengths = referee.gymnasium_returns(lambda o: np.asarray(act(o, jax.random.fold_in(base, next(steps)))),
                                                 gym_id, episodes, seed=key)
    return {"run": run_dir, "seed": seeds[seed_index], **batch_label(run_dir, seed_index), "gymnasium": gym_id,
            "env_steps": int(np.asarray(export["env_steps"])[seed_index]), "episodes": episodes,
            "policy": "sample" if sample else "mean",
            "return_mean": float(returns.mean()), "return_std": float(returns.std()), "returns": returns.tolist(),
            "length_mean": float(lengths.mean()), "lengths": lengths.tolist()}


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m imarl_jax.evaluate", description=__doc__.split("\n")[0])
    parser.add_argument("--run", required=True)
    parser.add_argument("--seed", type=int, default=0,
                        help="index of the seed within the run (a sweep's: grid point x seed, point-major)")
    parser.add_argument("--all-seeds", action="store_true", help="one JSON line per seed of the run")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--gymnasium", default=None, metavar="ID", help="referee: roll out in Gymnasium's ID (e.g. Hopper-v4)")
    parser.add_argument("--set", action="append", default=[], metavar="env.KEY=VALUE",
                        help="change the environment (MJX rollouts; e.g. env.solver_iterations=16)")
    parser.add_argument("--sample", action="store_true", help="draw the actions from the policy instead of its mean")
    parser.add_argument("--step", type=int, default=None, metavar="N",
                        help="evaluate the checkpoint of env step N (its light export exports/N.npz; default: the latest)")
    args = parser.parse_args(argv)
    if args.gymnasium and args.set:
        from envs.schema import ConfigError
        raise ConfigError("--set: not with --gymnasium (the referee's environment is Gymnasium's own)")

    if args.all_seeds:
        indices = list(range(seed_count(args.run, args.step)))
    else:
        indices = [args.seed]
    if args.gymnasium:  # the referee steps one CPU simulator at a time: seed by seed
        reports = (evaluate_in_gymnasium(args.run, args.gymnasium, i, args.episodes, sample=args.sample, step=args.step)
                   for i in indices)
    else:
        reports = evaluate_seeds(args.run, indices, args.episodes, env_overrides=args.set, sample=args.sample,
                                 step=args.step)
    for report in reports:
        print(json.dumps(report), flush=True)


main = cli_main(main)

if __name__ == "__main__":
    main()
