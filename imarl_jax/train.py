"""Training: the typed training state, `make_train`, one iteration as one XLA program, and the CLI.

    trainer = make_train(config)
    state = trainer.init(jax.random.PRNGKey(0))            # or jax.vmap(trainer.init)(keys)
    state, metrics = trainer.advance(state, hparams, 100)  # 100 iterations inside lax.scan

One iteration: act in E environments (automatic reset), store the time step, run the policy
updates once replay holds `start_size` steps (fitting the state rescaling the first time), advance
the ReF-ER schedules, refresh the V-tbc targets at amortised intervals, accumulate metrics.
Python runs only between chunks of iterations, to log and checkpoint.

    python -m imarl_jax.train --config configs/swarm_rl.yaml [--set k=v ...] [--seeds S]
                              [--out runs/NAME] [--resume runs/NAME]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from imarl_jax import distributions, networks, replay, vracer
from imarl_jax.config import Config, cli_main, load_config, save_config


@struct.dataclass
class Scaler:
    """Per-dimension observation rescaling, fitted once on replay (identity before that)."""
    mean: jax.Array
    std: jax.Array
    fitted: jax.Array

    def apply(self, obs: jax.Array) -> jax.Array:
        return (obs - self.mean) / self.std


@struct.dataclass
class EpisodeTracker:
    """Running sums of the unfinished episode of every environment."""
    returns: jax.Array   # [E] environment return, averaged over agents
    length: jax.Array    # [E] int32
    info: dict           # name -> [E] running sums of per-step scalars (rotation, polarization)


@struct.dataclass
class MetricSums:
    """Accumulated since the last log line."""
    episodes: jax.Array
    returns: jax.Array
    length: jax.Array
    info: dict           # name -> sum over finished episodes of the episode's time average
    loss: jax.Array
    updates: jax.Array


@struct.dataclass
class TrainState:
    policy_params: Any
    policy_opt: Any
    replay: replay.ReplayMemory
    env_state: Any
    obs: jax.Array            # [E, N, D] raw observation of the current state
    episodes: EpisodeTracker
    refer: vracer.ReferState
    scaler: Scaler
    key: jax.Array
    env_steps: jax.Array      # int32: time steps taken, summed over environments
    metrics: MetricSums


@dataclasses.dataclass(frozen=True)
class Trainer:
    config: Config
    env: Any
    network: networks.PolicyValue
    policy: vracer.Policy
    optimizer: Any
    updates_per_iteration: int
    info_keys: tuple

    def hparams(self) -> vracer.HParams:
        return vracer.HParams.from_config(self.config.vracer)

    # -- initial state
    def init(self, key: jax.Array) -> TrainState:
        env, cfg = self.env, self.config
        e = cfg.train.num_envs
        k_params, k_env, key = jax.random.split(key, 3)
        dummy = jnp.zeros((env.num_agents, env.obs_dim), jnp.float32)
        params = self.network.init(k_params, dummy)
        env_state, obs = jax.vmap(env.reset)(jax.random.split(k_env, e))
        mem = replay.init(cfg.replay.capacity, e, env.num_agents, env.obs_dim, env.act_dim, env.episode_length)
        zeros_e = jnp.zeros((e,), jnp.float32)
        return TrainState(
            policy_params=params, policy_opt=self.optimizer.init(params), replay=mem,
            env_state=env_state, obs=obs,
            episodes=EpisodeTracker(returns=zeros_e, length=jnp.zeros((e,), jnp.int32),
                                    info={k: zeros_e for k in self.info_keys}),
            refer=vracer.ReferState.init(self.hparams()),
            scaler=Scaler(mean=jnp.zeros((env.obs_dim,)), std=jnp.ones((env.obs_dim,)), fitted=jnp.bool_(False)),
            key=key, env_steps=jnp.int32(0), metrics=self._zero_metrics())

    def _zero_metrics(self) -> MetricSums:
        z = jnp.float32(0)
        return MetricSums(episodes=z, returns=z, length=z, info={k: z for k in self.info_keys}, loss=z, updates=z)

    # -- schedule: every seed runs in lockstep, so when to learn is a function of the iteration
    # index alone. Keeping these predicates unbatched keeps `lax.cond` a real branch under the
    # seed vmap (a batched predicate would turn it into a select that runs the O(capacity) branch
    # of every cond on every iteration).
    def first_ready_iteration(self) -> int:
        return max(0, math.ceil(self.config.replay.start_size / self.config.train.num_envs) - 1)

    def updates_before(self, step: jax.Array) -> jax.Array:
        """Policy updates done before iteration `step` (0-based)."""
        return self.updates_per_iteration * jnp.maximum(0, step - self.first_ready_iteration())

    # -- one iteration
    def iteration(self, state: TrainState, hp: vracer.HParams, step: jax.Array) -> TrainState:
        env, cfg = self.env, self.config
        e = cfg.train.num_envs
        key, k_act, k_env, k_reset, k_update = jax.random.split(state.key, 5)
        scaled = state.scaler.apply(state.obs)
        value, mean, std = self.network.apply(state.policy_params, scaled)
        action = distributions.sample(self.policy.kind, k_act, mean, std, self.policy.low, self.policy.high)
        env_state, next_obs, reward, terminated, truncated, info = jax.vmap(env.step)(
            state.env_state, action, jax.random.split(k_env, e))
        terminated = jnp.any(terminated, axis=-1)
        truncated = jnp.any(truncated, axis=-1) & ~terminated
        done = terminated | truncated
        next_scaled = state.scaler.apply(next_obs)
        final_value = self.network.apply(state.policy_params, next_scaled)[0]  # V of the real final state
        mem = replay.insert(state.replay, scaled, action, mean, std, reward, value, terminated, truncated,
                            next_scaled, final_value)
        tracker, metrics = self._track(state.episodes, state.metrics, reward, info, done)

        # Automatic reset: the stored transition above already holds the real final state.
        reset_state, reset_obs = jax.vmap(env.reset)(jax.random.split(k_reset, e))
        pick = lambda fresh, old: jnp.where(done.reshape((-1,) + (1,) * (old.ndim - 1)), fresh, old)  # noqa: E731
        env_state = jax.tree_util.tree_map(pick, reset_state, env_state)
        obs = pick(reset_obs, next_obs)
        state = state.replace(replay=mem, env_state=env_state, obs=obs, episodes=tracker, metrics=metrics,
                              key=key, env_steps=state.env_steps + e)
        first = self.first_ready_iteration()
        state = jax.lax.cond(step == first, self._fit_scaler, lambda s, h: s, state, hp)
        before = self.updates_before(step)
        every = cfg.replay.refresh_every
        refresh_due = (before + self.updates_per_iteration) // every != before // every
        return jax.lax.cond(step >= first, lambda s, h, k: self._learn(s, h, k, refresh_due),
                            lambda s, h, k: s, state, hp, k_update)

    def _track(self, tracker: EpisodeTracker, metrics: MetricSums, reward, info, done):
        returns = tracker.returns + jnp.mean(reward, axis=-1)
        length = tracker.length + 1
        sums = {k: tracker.info[k] + info[k] for k in self.info_keys}
        finished = done.astype(jnp.float32)
        metrics = metrics.replace(
            episodes=metrics.episodes + jnp.sum(finished),
            returns=metrics.returns + jnp.sum(finished * returns),
            length=metrics.length + jnp.sum(finished * length),
            info={k: metrics.info[k] + jnp.sum(finished * sums[k] / length) for k in self.info_keys})
        keep = 1.0 - finished
        tracker = EpisodeTracker(returns=returns * keep, length=jnp.where(done, 0, length),
                                 info={k: sums[k] * keep for k in self.info_keys})
        return tracker, metrics

    def _value_fn(self, params):
        return lambda obs: self.network.apply(params, obs)[0]

    def _fit_scaler(self, state: TrainState, hp: vracer.HParams) -> TrainState:
        """Once: moments over replay, rescale replay in place; later observations use them too."""
        mean, std = replay.observation_moments(state.replay)
        mem = replay.rescale(state.replay, mean, std)
        mem = replay.refresh_final_values(mem, self._value_fn(state.policy_params))
        return state.replace(replay=mem, scaler=Scaler(mean=mean, std=std, fitted=jnp.bool_(True)))

    def _learn(self, state: TrainState, hp: vracer.HParams, key: jax.Array, refresh_due: jax.Array) -> TrainState:
        cfg = self.config

        def one_update(i, carry):
            params, opt, mem, refer, loss = carry
            params, opt, mem, refer, stats = vracer.update(
                params, opt, mem, refer, jax.random.fold_in(key, i), hp, self.policy, self.optimizer,
                cfg.vracer.batch_size, cfg.vracer.log_rho_clip)
            return params, opt, mem, refer, loss + stats["loss"]

        carry = (state.policy_params, state.policy_opt, state.replay, state.refer, jnp.float32(0))
        params, opt, mem, refer, loss = jax.lax.fori_loop(0, self.updates_per_iteration, one_update, carry)

        def refresh(m):
            m = replay.refresh_final_values(m, self._value_fn(params))
            return replay.refresh_vtbc(m, hp.gamma)

        mem = jax.lax.cond(refresh_due, refresh, lambda m: m, mem)
        metrics = state.metrics.replace(loss=state.metrics.loss + loss,
                                        updates=state.metrics.updates + self.updates_per_iteration)
        return state.replace(policy_params=params, policy_opt=opt, replay=mem, refer=refer, metrics=metrics)

    # -- chunks
    def advance(self, states: TrainState, hp: vracer.HParams, step: jax.Array, num_iterations: int):
        """Run `num_iterations` iterations of seed-batched `states` (leading seed axis) in one
        lax.scan, starting at iteration index `step`; return the states (metric sums reset) and
        the per-seed summary of the metrics accumulated during the chunk."""
        def body(carry, _):
            states, i = carry
            states = jax.vmap(lambda s: self.iteration(s, hp, i))(states)
            return (states, i + 1), None

        (states, _), _ = jax.lax.scan(body, (states, jnp.asarray(step, jnp.int32)), None, length=num_iterations)
        summary = jax.vmap(self.summarise)(states)
        return states.replace(metrics=jax.vmap(lambda _: self._zero_metrics())(states.env_steps)), summary

    def summarise(self, state: TrainState) -> dict:
        m = state.metrics
        per_episode = lambda x: jnp.where(m.episodes > 0, x / jnp.maximum(m.episodes, 1), jnp.nan)  # noqa: E731
        out = {"env_steps": state.env_steps, "policy_updates": state.refer.num_updates,
               "episodes": m.episodes, "episode_return": per_episode(m.returns),
               "episode_length": per_episode(m.length), "beta": state.refer.beta,
               "off_policy_fraction": state.replay.off_policy_fraction(),
               "learning_rate": state.refer.learning_rate, "cutoff": state.refer.cutoff,
               "loss": jnp.where(m.updates > 0, m.loss / jnp.maximum(m.updates, 1), jnp.nan),
               "replay_size": state.replay.size * self.config.train.num_envs}
        out.update({k: per_episode(v) for k, v in m.info.items()})
        return out


def make_train(config: Config) -> Trainer:
    env = config.env.make()
    v = config.vracer
    half_range = 0.5 * (env.action_high - env.action_low)
    network = networks.PolicyValue(
        act_dim=env.act_dim, action_low=env.action_low, action_high=env.action_high,
        initial_std=v.initial_std * half_range,
        widths=(config.networks.policy_width,) * config.networks.policy_depth,
        output_scale=config.networks.output_scale)
    policy = vracer.Policy(apply=network.apply, kind=v.distribution, low=env.action_low, high=env.action_high)
    updates = max(1, int(round(config.train.updates_per_step * config.train.num_envs)))
    info_keys = ("rotation", "polarization") if config.env.name == "swarm" else ()
    return Trainer(config=config, env=env, network=network, policy=policy,
                   optimizer=vracer.make_optimizer(v), updates_per_iteration=updates, info_keys=info_keys)


# ----------------------------------------------------------------------------- the run loop


def seeds_of(config: Config, num_seeds: int) -> list[int]:
    return list(range(config.train.seed, config.train.seed + num_seeds))


def init_states(trainer: Trainer, seeds: Sequence[int]) -> TrainState:
    keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
    return jax.jit(jax.vmap(trainer.init))(keys)


def make_advance(trainer: Trainer, num_iterations: int):
    """jit of one chunk over seed-batched states: `advance(states, hparams, step)`. The states'
    buffers are donated (replay is large)."""
    return jax.jit(lambda s, h, step: trainer.advance(s, h, step, num_iterations), donate_argnums=(0,))


def _finite(tree) -> bool:
    leaves = [x for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)]
    return all(bool(jnp.all(jnp.isfinite(x))) for x in leaves)


class NonFiniteError(RuntimeError):
    pass


def run(config: Config, out_dir: str, num_seeds: int = 1, resume: bool = False, progress: bool | None = None,
        echo=print) -> dict:
    """Train (or resume) a run directory; returns the summary dict that is also written to disk."""
    from imarl_jax import checkpoint, metrics as metrics_lib

    trainer = make_train(config)
    tc = config.train
    e = tc.num_envs
    os.makedirs(out_dir, exist_ok=True)
    if resume:
        _, state, seeds = checkpoint.restore(out_dir, trainer=trainer)
    else:
        save_config(config, os.path.join(out_dir, "config.yaml"))
        seeds = seeds_of(config, num_seeds)
        with open(os.path.join(out_dir, "seeds.json"), "w") as f:
            json.dump(seeds, f)
        state = init_states(trainer, seeds)
    hp = trainer.hparams()
    total_iterations = math.ceil(tc.total_steps / e)
    chunk = max(1, tc.log_every // e)
    done_iterations = int(np.asarray(state.env_steps)[0]) // e
    logger = metrics_lib.MetricsLogger(out_dir, seeds, tensorboard=tc.tensorboard)
    show = tc.progress if progress is None else progress
    bar = metrics_lib.progress_bar(tc.total_steps, done_iterations * e, show)
    advances: dict[int, Any] = {}
    start_wall = time.time()
    last_checkpoint = done_iterations * e
    last_good = checkpoint.latest_step(out_dir)
    summary_rows: list[dict] = []
    while done_iterations < total_iterations:
        n = min(chunk, total_iterations - done_iterations)
        if n not in advances:
            advances[n] = make_advance(trainer, n)
        state, chunk_metrics = advances[n](state, hp, jnp.int32(done_iterations))
        chunk_metrics = jax.device_get(chunk_metrics)
        done_iterations += n
        env_steps = done_iterations * e
        rows = logger.log(chunk_metrics, wall_time=time.time() - start_wall)
        summary_rows = rows
        bar.update(n * e)
        bar.set_postfix(metrics_lib.postfix(rows))
        if not _finite(state.policy_params) or not all(np.isfinite(r["loss"]) for r in rows if r["loss"] is not None):
            bar.close()
            logger.close()
            where = f"checkpoint at step {last_good}" if last_good is not None else "no checkpoint yet"
            raise NonFiniteError(f"NaN or infinity in the policy at env step {env_steps}; training stopped; "
                                 f"last good {where} in {os.path.join(out_dir, 'checkpoints')}")
        if env_steps - last_checkpoint >= tc.checkpoint_every or done_iterations >= total_iterations:
            checkpoint.save(out_dir, state, env_steps, keep=tc.keep_checkpoints)
            last_checkpoint, last_good = env_steps, env_steps
    bar.close()
    logger.close()
    summary = {"run_dir": out_dir, "seeds": seeds, "env_steps": int(done_iterations * e),
               "wall_time_s": time.time() - start_wall, "backend": jax.default_backend(),
               "device": getattr(jax.devices()[0], "device_kind", "cpu"),
               "final": summary_rows, "checkpoint": checkpoint.latest_step(out_dir)}
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    return summary


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m imarl_jax.train", description=__doc__.split("\n")[0])
    parser.add_argument("--config", default=None, help="YAML config (default: configs/quickstart.yaml)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    parser.add_argument("--seeds", type=int, default=1, help="seeds train.seed .. train.seed+S-1, vmapped")
    parser.add_argument("--out", default=None, help="run directory (default runs/<config name>)")
    parser.add_argument("--resume", default=None, metavar="RUN_DIR", help="continue a run from its last checkpoint")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    from envs.schema import ConfigError
    if args.seeds < 1:
        raise ConfigError(f"--seeds: {args.seeds} is out of range; must be >= 1")
    if args.resume:
        config = load_config(os.path.join(args.resume, "config.yaml"), args.set)
        out = args.resume
    else:
        config = load_config(args.config, args.set)
        name = os.path.splitext(os.path.basename(args.config or "quickstart.yaml"))[0]
        out = args.out or os.path.join("runs", name)
    try:
        summary = run(config, out, num_seeds=args.seeds, resume=bool(args.resume),
                      progress=False if args.no_progress else None)
    except NonFiniteError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(1) from None
    last = summary["final"]
    print(json.dumps({"run_dir": out, "env_steps": summary["env_steps"], "wall_time_s": round(summary["wall_time_s"], 1),
                      "episode_return": [r["episode_return"] for r in last],
                      **({"rotation": [r.get("rotation") for r in last]} if last and "rotation" in last[0] else {})}))


main = cli_main(main)

if __name__ == "__main__":
    main()
