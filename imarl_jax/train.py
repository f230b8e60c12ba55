"""Training: the typed training state, `make_train`, one iteration as one XLA program, and the CLI.

    trainer = make_train(config)
    state = trainer.init(jax.random.PRNGKey(0))            # or jax.vmap(trainer.init)(keys)
    state, metrics = trainer.advance(state, hparams, 100)  # 100 iterations inside lax.scan

One iteration: act in E environments (automatic reset), store the time step, and once replay
holds `start_size` steps run the policy updates (advancing the ReF-ER schedules) and accumulate
metrics. Iterations run in blocks; between blocks come the amortised O(capacity) steps: fitting
the state rescaling (once), refreshing the V-tbc targets, and with `gcl.enabled` (IMARL) learning
the reward: once replay is ready the demonstration controller is fitted and the background set
seeded from replay; every `gcl.reward_every` environment steps one episode and its policy
snapshot enter the background set, the reward takes one Adam step, every replay reward is
re-evaluated and the V-tbc targets recomputed. With `reward.from` the replay rewards come from a
frozen learned reward. Python runs only between chunks of blocks, to log and checkpoint.

    python -m imarl_jax.train --config configs/swarm_rl.yaml [--set k=v ...] [--seeds S]
                              [--out runs/NAME] [--resume runs/NAME]

`--resume` continues from the run's full checkpoint; `--set warm_start.from=RUN` starts a new run
from another's light export (warm_start.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import sys
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from imarl_jax import bc, distributions, gcl, networks, replay, vracer
from imarl_jax.config import DEFAULT_CONFIG, Config, cli_main, load_config, load_run_config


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
    learned: jax.Array | None = None  # [E] the learned reward replay stores, averaged over agents


@struct.dataclass
class MetricSums:
    """Accumulated since the last log line."""
    episodes: jax.Array
    returns: jax.Array
    length: jax.Array
    info: dict           # name -> sum over finished episodes of the episode's time average
    loss: jax.Array
    updates: jax.Array
    reward: dict         # GCL statistic -> sum over the reward updates since the last log
    reward_updates: jax.Array
    episode_log: jax.Array    # [EPISODE_LOG, 2 + info]: end step, return, info time averages
    episode_log_count: jax.Array
    learned_returns: jax.Array | None = None  # sum over finished episodes of their learned return


EPISODE_LOG = 256  # finished episodes recorded one by one per log interval (the means use all)


SATURATION_ROWS = 1024  # newest replay rows whose behaviour policy the log's mean_at_bound describes

REWARD_STATS = ("demo_return", "background_return", "log_z", "ess", "ess_z", "background_share", "objective",
                "demo_level")


@struct.dataclass
class HParams:
    """Every traced hyper-parameter of a run (a sweep over these is a vmap)."""
    vracer: vracer.HParams
    gcl: gcl.HParams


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
    gcl: gcl.GCLState | None = None   # reward params, background set, log-q cache (IMARL only)


@dataclasses.dataclass(frozen=True)
class Trainer:
    config: Config
    env: Any
    network: networks.PolicyValue
    policy: vracer.Policy
    optimizer: Any
    updates_per_iteration: int
    info_keys: tuple
    reward_network: networks.Reward
    reward_optimizer: Any
    frozen_reward: gcl.LearnedReward | None = None
    demos: gcl.DemoData | None = None   # host arrays; passed into the program, not baked into it
    initial_params: Any = None          # reward.init_policy: the source run's policy ...
    initial_scaler: "Scaler | None" = None  # ... and its fitted observation scaling
    warm_start_iterations: int = 0      # warm_start: the iteration this run starts at (replay refills from there)

    @property
    def learns_reward(self) -> bool:
        return self.config.gcl.enabled

    @property
    def uses_learned_reward(self) -> bool:
        """The policy learns from a learned reward (GCL's, or a frozen one), not the environment's."""
        return self.learns_reward or self.config.reward.from_run is not None

    @property
    def negative_batch(self) -> int:
        """M3: negatives per reward update (0: none configured)."""
        return self.config.gcl.negative_batch if self.config.gcl.negatives else 0

    @property
    def reward_stats(self) -> tuple[str, ...]:
        return (REWARD_STATS + (("negative_return",) if self.negative_batch else ())
                + (("absorbing_reward",) if self.config.gcl.absorbing else ()))

    @property
    def background_slots(self) -> int:
        return self.config.gcl.background_size // self.env.num_agents

    def hparams(self) -> HParams:
        return hparams_of(self.config)

    def demo_data(self) -> gcl.DemoData | None:
        return None if self.demos is None else jax.tree_util.tree_map(jnp.asarray, self.demos)

    # -- initial state
    @property
    def clones_demos(self) -> bool:
        """gcl.bc_steps: the policy and its observation scaling start from behaviour cloning."""
        return self.learns_reward and self.config.gcl.bc_steps > 0 and not self.warm_start_iterations

    @property
    def keeps_scaler(self) -> bool:
        """The scaling is set at the start (a started, cloned or warm-started policy learned with it), not
        fitted on replay."""
        return self.initial_scaler is not None or self.clones_demos or self.warm_start_iterations > 0

    def init(self, key: jax.Array, hp: HParams | None = None, demos: gcl.DemoData | None = None) -> TrainState:
        """A fresh training state; `hp` (default: the config's) seeds the ReF-ER state. With
        `gcl.bc_steps` the policy is cloned from `demos` (default: the trainer's, which a jit
        would bake in as constants: `init_states` passes them as an argument)."""
        hp = self.hparams() if hp is None else hp
        env, cfg = self.env, self.config
        e = cfg.train.num_envs
        k_params, k_env, key = jax.random.split(key, 3)
        dummy = jnp.zeros((env.num_agents, env.obs_dim), jnp.float32)
        params = self.network.init(k_params, dummy)
        if self.initial_params is not None:
            params = self.initial_params
        scaler = self.initial_scaler or Scaler(mean=jnp.zeros((env.obs_dim,)), std=jnp.ones((env.obs_dim,)),
                                               fitted=jnp.bool_(False))
        if self.clones_demos:
            params, scaler = self._clone_demos(params, jax.random.fold_in(k_params, 2),
                                               self.demo_data() if demos is None else demos)
        env_state, obs = jax.vmap(env.reset)(jax.random.split(k_env, e))
        mem = replay.init(cfg.replay.capacity, e, env.num_agents, env.obs_dim, env.act_dim, env.episode_length)
        zeros_e = jnp.zeros((e,), jnp.float32)
        gcl_state = self._init_gcl_state(jax.random.fold_in(k_params, 1), params) if self.learns_reward else None
        return TrainState(
            policy_params=params, policy_opt=self.optimizer.init(params), replay=mem,
            env_state=env_state, obs=obs,
            episodes=EpisodeTracker(returns=zeros_e, length=jnp.zeros((e,), jnp.int32),
                                    info={k: zeros_e for k in self.info_keys},
                                    learned=zeros_e if self.uses_learned_reward else None),
            refer=vracer.ReferState.init(hp.vracer),
            scaler=scaler, key=key, env_steps=jnp.int32(0), metrics=self._zero_metrics(), gcl=gcl_state)

    def _clone_demos(self, params, key: jax.Array, demos: gcl.DemoData):
        g, p = self.config.gcl, self.policy
        demonstrations, _ = demos.split()  # never the negatives
        params, (mean, std), _ = bc.clone(self.network.apply, p.kind, p.low, p.high, params, demonstrations.obs,
                                          demonstrations.action, demonstrations.length, key, g.bc_steps,
                                          g.bc_batch, g.bc_learning_rate, fit_std=g.bc_fit_std)
        return params, Scaler(mean=mean, std=std, fitted=jnp.bool_(True))

    def _init_gcl_state(self, key: jax.Array, policy_params) -> gcl.GCLState:
        env, demos = self.env, self.demos
        reward_params = self.reward_network.init(key, jnp.zeros((self._reward_input_dim(),), jnp.float32))
        slots = self.background_slots
        columns = demos.num_trajectories + slots * env.num_agents
        a = env.act_dim
        blank = gcl.Controller(weights=jnp.zeros((env.obs_dim + 1, a)), std=jnp.ones((a,)))
        fixed = 2 if demos.negatives else 1
        return gcl.GCLState(
            params=reward_params, opt_state=self.reward_optimizer.init(reward_params), controller=blank,
            negative_controller=blank if demos.negatives else None,
            background=gcl.init_background(slots, env.episode_length, env.num_agents, env.obs_dim, a, policy_params),
            log_q=jnp.zeros((fixed + slots, columns), jnp.float32), num_updates=jnp.int32(0))

    def _zero_metrics(self) -> MetricSums:
        z = jnp.float32(0)
        return MetricSums(episodes=z, returns=z, length=z, info={k: z for k in self.info_keys}, loss=z, updates=z,
                          reward={k: z for k in self.reward_stats}, reward_updates=z,
                          episode_log=jnp.full((EPISODE_LOG, 2 + len(self.info_keys)), jnp.nan, jnp.float32),
                          episode_log_count=jnp.int32(0),
                          learned_returns=z if self.uses_learned_reward else None)

    # -- rewards: the environment's, a learned one (GCL) or a frozen learned one
    def _reward_input_dim(self) -> int:
        extra = self.env.act_dim if self.config.gcl.reward_input == "state_action" else 0
        return self.env.obs_dim + extra

    def reward_fn(self, params, obs: jax.Array, action: jax.Array) -> jax.Array:
        """Learned reward r(s, a) of rescaled observations [..., D] -> [...]."""
        x = jnp.concatenate([obs, action], axis=-1) if self.config.gcl.reward_input == "state_action" else obs
        return self.reward_network.apply(params, x)

    def absorbing_fn(self, params) -> jax.Array:
        """The learned reward of the absorbing state after a termination (`gcl.absorbing`)."""
        return self.reward_network.apply(params, jnp.zeros((self._reward_input_dim(),), jnp.float32),
                                         absorbing_state=True)

    def _absorbing_reward(self, state: TrainState) -> jax.Array | None:
        """The absorbing state's reward of the reward that replay stores (None: no absorbing state)."""
        if state.gcl is not None:
            return self.absorbing_fn(state.gcl.params) if self.config.gcl.absorbing else None
        if self.frozen_reward is not None:
            return self.frozen_reward.absorbing_reward(jnp.zeros((self.env.obs_dim,), jnp.float32),
                                                       jnp.zeros((self.env.act_dim,), jnp.float32))
        return None

    def _agent_rewards(self, learned: jax.Array) -> jax.Array:
        """Learned rewards [..., N] -> what replay gives each agent: its own (SPEC 5) or, with
        `gcl.policy_reward: mean`, the agents' mean at that step. Why the option: the forward RL
        mills on a reward shared by the school, and a mill is a collective state that no single
        fish reaches by improving its own reward alone (RESULTS, session 19)."""
        if self.config.gcl.policy_reward == "mean":
            return jnp.broadcast_to(jnp.mean(learned, axis=-1, keepdims=True), learned.shape)
        return learned

    def _replay_reward(self, state: TrainState, scaled_obs: jax.Array, action: jax.Array, env_reward: jax.Array):
        """The reward that replay stores for a transition."""
        if state.gcl is not None:
            return self._agent_rewards(self.reward_fn(state.gcl.params, scaled_obs, action))
        if self.frozen_reward is not None:
            return self._agent_rewards(self.frozen_reward(scaled_obs * state.scaler.std + state.scaler.mean, action))
        return env_reward

    def _policy_log_prob(self, params, obs, action):
        _, mean, std = self.network.apply(params, obs)
        return distributions.log_prob(self.policy.kind, action, mean, std, self.policy.low, self.policy.high)

    # -- schedule. Every seed runs in lockstep, so when to learn is a function of the iteration
    # index alone. A chunk is a loop over blocks of `block_length` iterations; inside a block each
    # iteration only acts, stores and updates (O(minibatch)). The O(capacity) steps (fitting the
    # rescaling, V-tbc refreshes, reward updates) run between blocks, under `lax.cond`s whose
    # predicates come from the unbatched iteration index, so they stay real branches under the
    # seed vmap (a batched predicate turns a cond into a select that runs both branches). The one
    # cond inside the iteration carries replay through the updates only; a cond that carried replay
    # around an O(capacity) branch made XLA copy replay fields through it on every trip (CPU:
    # 27 ms of a 29 ms iteration at 262,144 rows), and on a GPU each cond waits for its predicate.
    @property
    def refresh_iterations(self) -> int:
        """Iterations between V-tbc refreshes: `replay.refresh_every` policy updates, in whole iterations."""
        return max(1, self.config.replay.refresh_every // self.updates_per_iteration)

    @property
    def block_length(self) -> int:
        """Iterations per block: every amortised event falls on a block boundary."""
        b = self.refresh_iterations
        if self.learns_reward:
            b = math.gcd(b, self.config.gcl.reward_every // self.config.train.num_envs)
        return b

    def learning_starts(self) -> int:
        """Iterations before the first policy update: replay holds `start_size` time steps,
        rounded up to a block boundary (where the rescaling is fitted); counted from the warm start."""
        b = self.block_length
        return self.warm_start_iterations + math.ceil(math.ceil(self.config.replay.start_size / self.config.train.num_envs) / b) * b

    def chunk_iterations(self) -> int:
        """Iterations per logged chunk: `train.log_every` steps, rounded to whole blocks."""
        b = self.block_length
        return max(b, round(max(1, self.config.train.log_every // self.config.train.num_envs) / b) * b)

    def updates_before(self, step: jax.Array) -> jax.Array:
        """Policy updates done before iteration `step` (0-based)."""
        return self.updates_per_iteration * jnp.maximum(0, step - self.learning_starts())

    @staticmethod
    def _crossed(end, length, every, origin=0):
        """Whether a multiple of `every` (counted from `origin`) lies in (end - length, end]."""
        return (end - origin) // every != (end - length - origin) // every

    # -- one iteration
    def iteration(self, state: TrainState, hp: HParams, step: jax.Array, learning: bool = False) -> TrainState:
        """Act in every environment (automatic reset), store the time step and, with `learning`,
        run the policy updates once replay is ready (from `learning_starts()` on). `step` is the
        iteration index (unbatched)."""
        env = self.env
        e = self.config.train.num_envs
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

        def episode_ends(env_state):
            """V of the real final states, and the automatic reset of the finished environments
            (the transition stored below keeps the real final state)."""
            final_value = self.network.apply(state.policy_params, next_scaled)[0]
            reset_state, reset_obs = jax.vmap(env.reset)(jax.random.split(k_reset, e))
            pick = lambda fresh, old: jnp.where(done.reshape((-1,) + (1,) * (old.ndim - 1)), fresh, old)  # noqa: E731
            return final_value, jax.tree_util.tree_map(pick, reset_state, env_state), pick(reset_obs, next_obs)

        if env.fixed_length:
            # Every episode ends at the same iteration (all start at init, at step 0, and none
            # terminates; `step` is the state's true iteration index, as the replay row above
            # assumes too), so whether any ends is a function of the unbatched step: a real
            # branch under the seed vmap, which skips the reset (a fifth of the iteration's
            # operations on the swarm) and the final-state V on the other episode_length - 1
            # steps. Bitwise the same: a final value is only kept in replay on truncated steps.
            final_value, env_state, obs = jax.lax.cond(
                (step + 1) % env.episode_length == 0, episode_ends,
                lambda s: (jnp.zeros(value.shape, value.dtype), s, next_obs), env_state)
        else:
            final_value, env_state, obs = episode_ends(env_state)
        policy_reward = self._replay_reward(state, scaled, action, reward)
        rows = self._policy_reward_rows(policy_reward, hp, terminated, self._absorbing_reward(state))
        mem = replay.insert(state.replay, scaled, action, mean, std, rows, value,
                            terminated, truncated, next_scaled, final_value, row=step % state.replay.rows)  # == cursor
        tracker, metrics = self._track(state.episodes, state.metrics, reward, info, done, state.env_steps + e,
                                       learned_reward=policy_reward)
        state = state.replace(replay=mem, env_state=env_state, obs=obs, episodes=tracker, metrics=metrics,
                              key=key, env_steps=state.env_steps + e)
        if not learning:
            return state
        # The updates run inside a cond: its branch is a separate computation, which keeps XLA
        # from fusing the insert above into the minibatch gathers. Fused, a gather recomputes the
        # insert from the old buffer, so XLA copies whole replay fields every iteration (CPU,
        # 262,144 rows: 41 ms per iteration, 16-22 ms with the boundary; optimization_barrier did
        # not stop the fusion). The same cond skips the updates while replay fills: one block
        # program for both phases, so no cond on the block level, whose branches made XLA copy
        # all of replay on every block (CPU HLO: 1.3 GB per block at 262,144 rows).
        return jax.lax.cond(step >= self.learning_starts(), lambda s: self._learn(s, hp, k_update), lambda s: s,
                            state)

    def _block(self, state: TrainState, hp: HParams, start: jax.Array, length: int) -> TrainState:
        def body(s, i):
            return self.iteration(s, hp, start + i, learning=True), None
        return jax.lax.scan(body, state, jnp.arange(length, dtype=jnp.int32),
                            unroll=min(self.config.train.scan_unroll, length))[0]

    def _block_end(self, state: TrainState, hp: HParams, end: jax.Array, length: int, demos) -> TrainState:
        """The amortised events due at the end of the block of `length` iterations before `end`."""
        starts = self.learning_starts()
        learned = end - length >= starts  # the block ran policy updates
        step = end - 1                    # the iteration of the newest replay row
        first = (end >= starts) & ~learned  # replay reached start_size during this block
        # Two conds on one predicate: in one branch XLA copied the whole observation field twice
        # (the in-place rescaling loop, then the reward refresh loop; CPU HLO, 24 neighbours).
        if not self.keeps_scaler:  # a started or cloned policy keeps the scaling it learned with
            state = jax.lax.cond(first, lambda s: self._fit_scaler(s, hp), lambda s: s, state)
        if self.learns_reward:
            state = jax.lax.cond(first, lambda s: self._start_gcl(s, hp, step, demos), lambda s: s, state)
        if self.learns_reward:
            e = self.config.train.num_envs
            key, k_reward = jax.random.split(state.key)
            state = state.replace(key=key)

            def reward_branch(s):
                mine = self._crossed(end * e, length * e, hp.gcl.reward_every)  # a sweep point's own interval
                new = self._reward_update(s, hp, k_reward, step, demos, select=mine)
                # Only leaves the update changed are selected; replay was selected chunk by chunk
                # (a whole-array select would copy the packed observations).
                kept = jax.tree_util.tree_map(lambda a, b: b if a is b else jnp.where(mine, a, b),
                                              new.replace(replay=s.replay), s)
                return kept.replace(replay=new.replay)
            due = learned & self._crossed(end * e, length * e, self.config.gcl.reward_every)
            freeze = self.config.gcl.freeze_after
            if freeze is not None:  # static, so the cond stays a cond under the seed vmap
                due = due & (end * e <= freeze)
            state = jax.lax.cond(due, reward_branch, lambda s: s, state)
        due = learned & self._crossed(end, length, self.refresh_iterations, starts)
        return jax.lax.cond(due, lambda s: self._refresh(s, hp), lambda s: s, state)

    def _refresh(self, state: TrainState, hp: HParams) -> TrainState:
        mem = replay.refresh_final_values(state.replay, self._value_fn(state.policy_params))
        return state.replace(replay=replay.refresh_vtbc(mem, hp.vracer.gamma))

    def _track(self, tracker: EpisodeTracker, metrics: MetricSums, reward, info, done, env_steps,
               learned_reward=None):
        returns = tracker.returns + jnp.mean(reward, axis=-1)
        length = tracker.length + 1
        sums = {k: tracker.info[k] + info[k] for k in self.info_keys}
        finished = done.astype(jnp.float32)
        # One row per finished episode (end step, return, time averages), beyond the cap dropped.
        slot = metrics.episode_log_count + jnp.cumsum(done) - 1
        rows = jnp.stack([jnp.broadcast_to(env_steps, returns.shape).astype(jnp.float32), returns,
                          *[sums[k] / length for k in self.info_keys]], axis=-1)
        log = metrics.episode_log.at[jnp.where(done, slot, EPISODE_LOG)].set(rows, mode="drop")
        metrics = metrics.replace(episode_log=log, episode_log_count=metrics.episode_log_count + jnp.sum(done))
        metrics = metrics.replace(
            episodes=metrics.episodes + jnp.sum(finished),
            returns=metrics.returns + jnp.sum(finished * returns),
            length=metrics.length + jnp.sum(finished * length),
            info={k: metrics.info[k] + jnp.sum(finished * sums[k] / length) for k in self.info_keys})
        keep = 1.0 - finished
        learned = None
        if tracker.learned is not None:
            # The policy's own objective (undiscounted): does it gain on the reward it learns from?
            learned = tracker.learned + jnp.mean(learned_reward, axis=-1)
            metrics = metrics.replace(learned_returns=metrics.learned_returns + jnp.sum(finished * learned))
            learned = learned * keep
        tracker = EpisodeTracker(returns=returns * keep, length=jnp.where(done, 0, length),
                                 info={k: sums[k] * keep for k in self.info_keys}, learned=learned)
        return tracker, metrics

    def _value_fn(self, params):
        return lambda obs: self.network.apply(params, obs)[0]

    def _fit_scaler(self, state: TrainState, hp: HParams) -> TrainState:
        """Once: moments over replay, rescale replay in place; later observations use them too."""
        mean, std = replay.observation_moments(state.replay)
        mem = replay.rescale(state.replay, mean, std)
        mem = replay.refresh_final_values(mem, self._value_fn(state.policy_params))
        return state.replace(replay=mem, scaler=Scaler(mean=mean, std=std, fitted=jnp.bool_(True)))

    # -- reward learning (GCL)
    def _rescale(self, state: TrainState):
        return state.scaler.apply

    def _controller_fn(self, controller: gcl.Controller):
        return gcl.controller_log_prob(controller, self.policy.kind, self.policy.low, self.policy.high)

    def _insert_episode(self, state: TrainState, episodes: replay.Episodes, i, step, demos) -> TrainState:
        """Background insert of found episode i (a no-op when there is none)."""
        t = self.env.episode_length
        obs, action = replay.episode_steps(state.replay, episodes.start[i], episodes.env[i], t)
        controller_fns = tuple(self._controller_fn(c) for c in state.gcl.controllers)
        return state.replace(gcl=gcl.insert(state.gcl, obs, action, episodes.length[i], state.policy_params, step,
                                            self._policy_log_prob, controller_fns, demos, self._rescale(state),
                                            valid=episodes.valid[i]))

    def _insert_episodes(self, state: TrainState, episodes: replay.Episodes, step, demos) -> TrainState:
        """Background insert of every found episode (oldest first), all with the current policy as
        their snapshot: one row of log-densities for all of them (`gcl.insert_many`)."""
        t = self.env.episode_length
        oldest_first = jax.tree_util.tree_map(lambda x: x[::-1], episodes)
        obs, action = jax.vmap(lambda start, env: replay.episode_steps(state.replay, start, env, t))(
            oldest_first.start, oldest_first.env)
        controller_fns = tuple(self._controller_fn(c) for c in state.gcl.controllers)
        return state.replace(gcl=gcl.insert_many(state.gcl, obs, action, oldest_first.length, state.policy_params,
                                                 step, self._policy_log_prob, controller_fns, demos,
                                                 self._rescale(state), valid=oldest_first.valid))

    def _start_gcl(self, state: TrainState, hp: HParams, step, demos: gcl.DemoData) -> TrainState:
        """Once replay is ready (scaler fitted): fit the controller on the rescaled demonstrations
        (and one on the negatives), seed the background set with the newest episodes in replay,
        make replay rewards current."""
        rescale = self._rescale(state)

        def fit(part: gcl.DemoData) -> gcl.Controller:
            mask = bc.valid_mask(part.length, part.obs)
            d, a = part.obs.shape[-1], part.action.shape[-1]
            k = part.obs.shape[0]  # one chunk per episode, rescaled chunk by chunk
            return gcl.fit_controller(part.obs.reshape(k, -1, d), part.action.reshape(k, -1, a),
                                      mask.reshape(k, -1), transform=rescale)

        demonstrations, negatives = demos.split()
        g = state.gcl.replace(controller=fit(demonstrations),
                              negative_controller=None if negatives is None else fit(negatives))
        log_q = g.log_q
        for row, controller in enumerate(g.controllers):
            columns = gcl.demo_columns(self._controller_fn(controller), demos, rescale)
            log_q = log_q.at[row, :columns.shape[0]].set(columns)
        state = state.replace(gcl=g.replace(log_q=log_q))
        # Oldest of the found episodes first, so that the FIFO later evicts the oldest.
        state = self._insert_episodes(state, replay.finished_episodes(state.replay, self.background_slots), step,
                                      demos)
        if self.config.gcl.warmup_steps and not self.warm_start_iterations:  # static: without it the key stream
            # of earlier runs is unchanged; a warm-started reward is trained already
            key, k_warmup = jax.random.split(state.key)
            state = state.replace(key=key, gcl=self._warm_up_reward(state, hp, k_warmup, demos))
        return self._refresh_rewards(state, hp)

    def _warm_up_reward(self, state: TrainState, hp: HParams, key: jax.Array, demos) -> gcl.GCLState:
        """`gcl.warmup_steps` reward steps on the just seeded background set, each on a fresh
        minibatch (O(minibatch) each); counted in `gcl.num_updates` (logged `reward_updates`), not in the
        interval's reward averages."""
        rescale = self._rescale(state)

        def one_step(g, k):
            return self._reward_step(g, k, hp, demos, rescale)[0], None
        return jax.lax.scan(one_step, state.gcl, jax.random.split(key, self.config.gcl.warmup_steps))[0]

    def _reward_step(self, g: gcl.GCLState, key: jax.Array, hp: HParams, demos, rescale):
        """One Adam step of the reward on a fresh minibatch: (GCL state, stats)."""
        cfg = self.config.gcl
        return gcl.update(g, key, hp.gcl, self.reward_fn, self.reward_optimizer, demos, rescale,
                          cfg.demo_batch, cfg.background_batch, cfg.pooling, self.negative_batch,
                          self.absorbing_fn if cfg.absorbing else None)

    @staticmethod
    def _policy_reward_rows(reward, hp: HParams, terminated=None, absorbing=None):
        """What replay stores for the policy: `vracer.reward_scale` c x (reward + `vracer.reward_offset`
        b). With an absorbing state (reward `absorbing`, `gcl.absorbing`) a terminal step (`terminated`,
        reward's shape less the agent axis) also gets the discounted value of staying there for
        ever, gamma c (r_abs + b) / (1 - gamma): its V-tbc target bootstraps 0 after it."""
        rows = hp.vracer.reward_scale * (reward + hp.vracer.reward_offset)
        if absorbing is None:
            return rows
        gamma = hp.vracer.gamma
        stay = gamma * hp.vracer.reward_scale * (absorbing + hp.vracer.reward_offset) / (1.0 - gamma)
        return rows + jnp.where(terminated[..., None], stay, 0.0)

    def _refresh_rewards(self, state: TrainState, hp: HParams, select=None) -> TrainState:
        """Every replay reward (all entries, all agents) from the current reward network, then the
        V-tbc targets from them: O(capacity), once per reward update. With `select` (a traced
        bool) replay keeps its old rewards, targets and final values where it is false."""
        params, mem = state.gcl.params, state.replay
        absorbing = self._absorbing_reward(state)

        def rewards(obs, action, terminated):
            return self._policy_reward_rows(self._agent_rewards(self.reward_fn(params, obs, action)), hp,
                                            terminated, absorbing)
        mem = replay.recompute_rewards(mem, rewards, self.config.gcl.refresh_chunk, select)
        mem = replay.refresh_final_values(mem, self._value_fn(state.policy_params), select)
        return state.replace(replay=replay.refresh_vtbc(mem, hp.vracer.gamma, select))

    def _reward_update(self, state: TrainState, hp: HParams, key: jax.Array, step, demos, select=None) -> TrainState:
        cfg = self.config.gcl
        inserts = cfg.background_inserts
        newest = replay.finished_episodes(state.replay, inserts)
        fresh = newest.valid & (step - newest.age > state.gcl.background.last_insert_step)
        newest = newest.replace(valid=fresh)
        if inserts == 1:
            state = self._insert_episode(state, newest, 0, step, demos)
        else:  # oldest first, so that the FIFO evicts the oldest; O((pool + inserts x slots) x T)
            state = self._insert_episodes(state, newest, step, demos)

        def one_step(g, k):
            return self._reward_step(g, k, hp, demos, self._rescale(state))

        if cfg.reward_steps == 1:   # SPEC 5: one Adam step (and the key of every earlier run)
            g, stats = one_step(state.gcl, key)
        else:   # each step on a fresh minibatch; O(minibatch) each, the replay refresh stays one
            g, stats = jax.lax.scan(one_step, state.gcl, jax.random.split(key, cfg.reward_steps))
            stats = {k: jnp.mean(v) for k, v in stats.items()}
        m = state.metrics
        metrics = m.replace(reward={k: m.reward[k] + stats[k] for k in self.reward_stats},
                            reward_updates=m.reward_updates + 1)
        return self._refresh_rewards(state.replace(gcl=g, metrics=metrics), hp, select)

    def _learn(self, state: TrainState, hp: HParams, key: jax.Array) -> TrainState:
        cfg = self.config
        hp = hp.vracer

        n = self.updates_per_iteration
        # The minibatches of all n updates in one draw (replay's size is fixed until the next insert).
        draws = replay.draw(state.replay, key, cfg.vracer.batch_size, n)

        def one_update(i, carry, with_loss=False):
            params, opt, mem, refer = carry
            index = jax.tree_util.tree_map(lambda x: x[i], draws)
            params, opt, mem, refer, loss = vracer.update(params, opt, mem, refer, index, hp, self.policy,
                                                          self.optimizer, cfg.vracer.log_rho_clip, with_loss)
            return (params, opt, mem, refer), loss

        carry = (state.policy_params, state.policy_opt, state.replay, state.refer)
        # Unrolled up to 8 updates per trip: a loop on a GPU waits for its predicate on the host
        # every trip (with 32 environments, 32 updates per iteration: 4 trips, not 32).
        carry = jax.lax.fori_loop(0, n - 1, lambda i, c: one_update(i, c)[0], carry, unroll=max(1, min(n - 1, 8)))
        # Only the last update sums its loss (XLA drops the sum elsewhere): the logged loss is the
        # mean over one update per iteration, weighted by n so that loss / updates stays a mean.
        (params, opt, mem, refer), loss = one_update(n - 1, carry, with_loss=True)
        metrics = state.metrics.replace(loss=state.metrics.loss + n * loss, updates=state.metrics.updates + n)
        return state.replace(policy_params=params, policy_opt=opt, replay=mem, refer=refer, metrics=metrics)

    # -- chunks
    def advance(self, states: TrainState, hp: HParams, step: jax.Array, num_iterations: int,
                demos: gcl.DemoData | None = None):
        """Run `num_iterations` iterations of seed-batched `states` (leading seed axis) as a scan
        over blocks, starting at iteration index `step` (a block boundary); return the states (metric sums reset) and
        the per-seed summary of the metrics accumulated during the chunk. `hp` is shared by all
        seeds, or batched like the states (a hyper-parameter grid: `batch_hparams`). `demos`
        (shared by all seeds) is required when the reward is learned."""
        batch = states.env_steps.shape[0]
        hp_axis = 0 if jax.tree_util.tree_leaves(hp)[0].shape[:1] == (batch,) else None
        if self.learns_reward and demos is None:
            raise ValueError("a GCL trainer needs the demonstrations: advance(..., demos=trainer.demo_data())")

        per_seed = lambda f: jax.vmap(f, in_axes=(0, hp_axis))  # noqa: E731

        def block(states, start, length):
            states = per_seed(lambda s, h: self._block(s, h, start, length))(states, hp)
            return per_seed(lambda s, h: self._block_end(s, h, start + length, length, demos))(states, hp)

        b = self.block_length
        blocks, tail = divmod(num_iterations, b)
        step = jnp.asarray(step, jnp.int32)
        if blocks:
            states = jax.lax.fori_loop(0, blocks, lambda i, s: block(s, step + i * b, b), states)
        if tail:  # only the last chunk of a run that is not a whole number of blocks
            states = block(states, step + blocks * b, tail)
        summary = jax.vmap(self.summarise)(states)
        return states.replace(metrics=jax.vmap(lambda _: self._zero_metrics())(states.env_steps)), summary

    def _acting_saturation(self, mem: replay.ReplayMemory) -> dict:
        """`vracer.saturation` of the behaviour policy over the newest SATURATION_ROWS rows of
        replay (the acting policy on the states it visited lately), NaN before any row. Once per
        log line, O(SATURATION_ROWS)."""
        k = min(SATURATION_ROWS, mem.rows)
        back = jnp.arange(k)
        rows = (mem.cursor - 1 - back) % mem.rows
        weight = jnp.broadcast_to((back < mem.size)[:, None, None], (k,) + mem.steps.shape[1:3])
        recent = mem.replace(steps=mem.steps[rows])  # those rows first, then their fields (views)
        stats = vracer.saturation(self.policy, recent.mu_mean, recent.mu_std, weight.astype(jnp.float32))
        return {key: jnp.where(mem.size > 0, v, jnp.nan) for key, v in stats.items()}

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
        if m.learned_returns is not None:
            out["learned_return"] = per_episode(m.learned_returns)
        out.update(self._acting_saturation(state.replay))
        out["episode_log"] = m.episode_log
        if state.gcl is not None:
            per_update = lambda x: jnp.where(m.reward_updates > 0, x / jnp.maximum(m.reward_updates, 1), jnp.nan)  # noqa: E731
            out.update({k: per_update(m.reward[k]) for k in self.reward_stats})
            out["reward_updates"] = state.gcl.num_updates
            out["background_episodes"] = state.gcl.background.filled
        return out


def make_train(config: Config, load_data: bool = True) -> Trainer:
    """The trainer of a config. `load_data=False` skips the demonstrations and the frozen reward:
    enough to roll out or evaluate networks, not to initialise or advance a training state."""
    env = config.env.make()
    v = config.vracer
    half_range = 0.5 * (env.action_high - env.action_low)
    encodes_neighbours = config.networks.policy_encoder == "neighbours"  # validated: the env has neighbours
    if v.distribution == "squashed_normal":
        # Mean and std live in u = atanh((a - centre) / half_range): the box centre is u = 0, and near
        # it a u-std of sigma0 is sigma0 half-widths of action (as the other kinds start).
        mean_box, std0, std_cap = (-1.0, 1.0), v.initial_std, v.max_std
    else:
        mean_box, std0 = (env.action_low, env.action_high), v.initial_std * half_range
        std_cap = None if v.max_std is None else v.max_std * half_range
    network = networks.PolicyValue(
        act_dim=env.act_dim, action_low=mean_box[0], action_high=mean_box[1],
        initial_std=std0, max_std=std_cap,
        widths=(config.networks.policy_width,) * config.networks.policy_depth,
        output_scale=config.networks.output_scale,
        neighbour_features=env.neighbour_features if encodes_neighbours else 0,
        encoder_widths=(config.networks.encoder_width,) * config.networks.encoder_depth,
        separate_value=config.networks.separate_value, folded_bias=config.networks.folded_bias)
    policy = vracer.Policy(apply=network.apply, kind=v.distribution, low=env.action_low, high=env.action_high,
                           penalises_mean=v.mean_penalty > 0)
    updates = max(1, int(round(config.train.updates_per_step * config.train.num_envs)))
    info_keys = tuple(getattr(env, "info_keys", ()))  # per-step metrics the environment reports
    demos = load_demo_data(config, env) if config.gcl.enabled and load_data else None
    frozen, initial_params, initial_scaler = None, None, None
    if config.reward.from_run is not None and load_data:
        from imarl_jax import checkpoint
        r = config.reward
        source, export = checkpoint.load_source(r.from_run, r.seed, r.step, env=env)  # one read (a step restores)
        frozen = checkpoint.frozen_reward(source, export, r.seed)
        if r.init_policy:
            initial_params, mean, std = checkpoint.initial_policy(export, r.seed, network, env.obs_dim, r.from_run)
            initial_scaler = Scaler(mean=mean, std=std, fitted=jnp.bool_(True))
    if config.warm_start.from_run is not None and config.warm_start.step is None:
        raise ValueError("warm_start.step unset: make_train(warm_start.resolve(config))")
    warm = 0 if config.warm_start.from_run is None else config.warm_start.step // config.train.num_envs
    trainer = Trainer(config=config, env=env, network=network, policy=policy,
                      optimizer=vracer.make_optimizer(v), updates_per_iteration=updates, info_keys=info_keys,
                      reward_network=make_reward_network(config), reward_optimizer=gcl.make_optimizer(config.gcl),
                      frozen_reward=frozen, demos=demos, initial_params=initial_params, initial_scaler=initial_scaler,
                      warm_start_iterations=warm)
    if warm:
        from imarl_jax import warm_start
        warm_start.check_grid(trainer)
    return trainer


def make_reward_network(config: Config) -> networks.Reward:
    n = config.networks
    env = config.env.make() if n.reward_encoder == "neighbours" else None  # validated: the env has neighbours
    return networks.Reward(widths=(n.reward_width,) * n.reward_depth, output_scale=n.output_scale,
                           neighbour_features=env.neighbour_features if env else 0,
                           encoded_dim=env.obs_dim if env else 0,
                           encoder_widths=(n.encoder_width,) * n.encoder_depth, absorbing=config.gcl.absorbing)


def load_demo_data(config: Config, env) -> gcl.DemoData:
    """The configured demonstrations, checked against the environment (a bad file: one-line error)."""
    from imarl_jax import demos as demos_lib

    def read(path):
        if path == config.gcl.negatives and not os.path.exists(path):
            raise demos_lib.DemoFileError(f"gcl.negatives: {path} not found")
        data = demos_lib.load(path, env_name=config.env.name, obs_dim=env.obs_dim, act_dim=env.act_dim,
                              num_agents=env.num_agents)
        if data.obs.shape[1] != env.episode_length:
            raise demos_lib.DemoFileError(f"{path}: episodes have {data.obs.shape[1]} steps, the environment "
                                          f"{env.episode_length} (env.episode_length)")
        return data

    data = read(config.gcl.demos)
    if config.gcl.negatives is None:
        return gcl.DemoData(obs=data.obs, action=data.actions, length=data.lengths)
    negatives = read(config.gcl.negatives)
    join = lambda a, b: np.concatenate([a, b]).astype(a.dtype)  # noqa: E731
    return gcl.DemoData(obs=join(data.obs, negatives.obs), action=join(data.actions, negatives.actions),
                        length=join(data.lengths, negatives.lengths), negatives=negatives.obs.shape[0])


# ----------------------------------------------------------------------------- the run loop


def seeds_of(config: Config, num_seeds: int) -> list[int]:
    return list(range(config.train.seed, config.train.seed + num_seeds))


def init_states(trainer: Trainer, seeds: Sequence[int], hp: HParams | None = None) -> TrainState:
    """States of `seeds` with a leading axis; `hp` shared, or batched like `seeds` (a grid)."""
    keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
    hp = trainer.hparams() if hp is None else hp
    hp_axis = 0 if jax.tree_util.tree_leaves(hp)[0].shape[:1] == (len(seeds),) else None
    demos = trainer.demo_data() if trainer.clones_demos else None  # an argument, not constants in the program
    return jax.jit(jax.vmap(trainer.init, in_axes=(0, hp_axis, None)))(keys, hp, demos)


def batch_hparams(points: Sequence[HParams], num_seeds: int) -> HParams:
    """Grid points [G] x seeds [S] -> one HParams tree with a leading G*S axis (point-major)."""
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *points)
    return jax.tree_util.tree_map(lambda x: jnp.repeat(x, num_seeds, axis=0), stacked)


def make_advance(trainer: Trainer, num_iterations: int):
    """jit of one chunk over seed-batched states: `advance(states, hparams, step[, demos])`. The
    states' buffers are donated (replay is large); the demonstrations are an argument, not a
    constant baked into the program."""
    return jax.jit(lambda s, h, step, demos=None: trainer.advance(s, h, step, num_iterations, demos),
                   donate_argnums=(0,))


def hparams_of(config: Config) -> HParams:
    return HParams(vracer=vracer.HParams.from_config(config.vracer), gcl=gcl.HParams.from_config(config.gcl))


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m imarl_jax.train", description=__doc__.split("\n")[0])
    parser.add_argument("--config", default=None, help="YAML config (default: configs/quickstart.yaml)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    parser.add_argument("--seeds", type=int, default=1, help="seeds train.seed .. train.seed+S-1, vmapped")
    parser.add_argument("--out", default=None, help="run directory (default runs/<config name>)")
    parser.add_argument("--resume", default=None, metavar="RUN_DIR", help="continue a run from its last checkpoint")
    parser.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                        help="checkpoint and stop after the chunk that passes this wall time (resume later)")
    parser.add_argument("--sweep", action="append", default=[], metavar="SECTION.KEY=V1,V2,...",
                        help="a grid axis (repeatable); see imarl_jax/sweep.py")
    parser.add_argument("--distributed", action="store_true",
                        help="jax.distributed.initialize() first (multi-host; one process per host)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    from envs.schema import ConfigError
    from imarl_jax import runner  # the host loop; it imports this module
    if args.distributed:
        jax.distributed.initialize()  # coordinator and process ids from the environment (SLURM, ...)
    from imarl_jax.config import read_yaml
    in_file = not args.resume and "sweep" in read_yaml(args.config or DEFAULT_CONFIG)
    if args.sweep or in_file or (args.resume and os.path.exists(os.path.join(args.resume, "sweep.json"))):
        result = runner.run_sweep(args.config, args.set, args.sweep, args.seeds, args.out, args.resume,
                                  False if args.no_progress else None, args.time_limit)
        print(json.dumps(result))
        _exit_if_signalled([g["stopped_by"] for g in result["groups"]])
        return
    if args.seeds < 1:
        raise ConfigError(f"--seeds: {args.seeds} is out of range; must be >= 1")
    if args.time_limit is not None and args.time_limit <= 0:
        raise ConfigError(f"--time-limit: {args.time_limit} is out of range; must be > 0")
    if args.resume:
        config = load_run_config(args.resume, args.set)
        out = args.resume
    else:
        config = load_config(args.config, args.set)
        name = os.path.splitext(os.path.basename(args.config or "quickstart.yaml"))[0]
        out = args.out or os.path.join("runs", name)
    try:
        summary = runner.run(config, out, num_seeds=args.seeds, resume=bool(args.resume),
                      progress=False if args.no_progress else None, time_limit_s=args.time_limit)
    except runner.NonFiniteError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(1) from None
    last = summary["final"]
    fields = ["episode_return", "rotation", "learned_return", "demo_return", "background_return"]
    reached = {k: [r.get(k) for r in last] for k in fields if last and k in last[0]}
    state_word = ("finished" if summary["finished"] else
                  f"stopped by {summary['stopped_by'] or 'the time limit'} (continue with --resume {out})")
    print(f"{state_word}: {summary['env_steps']} environment steps in {summary['wall_time_s']:.0f} s; latest "
          + ", ".join(f"{k} {_fmt(v)}" for k, v in reached.items())
          + f"\nfiles: {out}/ (config.yaml, metrics.jsonl, summary.json, export.npz, exports/, checkpoints/)", file=sys.stderr)
    print(json.dumps({"run_dir": out, "env_steps": summary["env_steps"], "finished": summary["finished"],
                      "wall_time_s": round(summary["wall_time_s"], 1), **reached}))
    _exit_if_signalled([summary["stopped_by"]])


def _exit_if_signalled(stopped_by) -> None:
    """Exit 128 + signal number (the shell's convention) after a clean stop on SIGINT / SIGTERM,
    so that scripts and schedulers see an unfinished run."""
    for reason in stopped_by:
        from imarl_jax import runner
        if reason and reason != runner.TIME_LIMIT:
            raise SystemExit(128 + int(signal.Signals[reason]))


def _fmt(values) -> str:
    return "/".join("nan" if v is None or not np.isfinite(v) else f"{v:.3g}" for v in values)



main = cli_main(main)

if __name__ == "__main__":
    main()
