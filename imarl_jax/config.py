"""Configuration: YAML files validated into frozen, typed dataclasses.

    config = load_config("configs/swarm_rl.yaml", overrides=["vracer.gamma=0.99"])

Every key is checked before anything compiles; a bad one raises `ConfigError` with one line naming
the key and what is allowed, and `cli_main` turns that into exit code 2 without a traceback.
Sizes that shape the compiled program (widths, capacities, E, N, T, batch sizes) are plain fields;
the numeric hyper-parameters that a sweep may vary are gathered by `train.HParams` as traced leaves.
Where the paper, the Korali defaults and the authors' swarm script differ, the comment says which
value is the default and why.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from typing import Any, Callable, Mapping, Sequence

import yaml

import envs
from envs.schema import ConfigError, build, spec, to_dict

DEFAULT_CONFIG = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs",
                              "quickstart.yaml")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """`name` plus the environment's own validated options (flat: `env.num_fish`)."""
    name: str = "swarm"
    params: Any = None

    def make(self) -> envs.Environment:
        return envs.make_from_params(self.name, self.params)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    total_steps: int = spec(5_000_000, low=1, doc="environment steps (time steps of one environment, all agents)")
    num_envs: int = spec(1, low=1, doc="E parallel environments")
    log_every: int = spec(50_000, low=1, doc="environment steps between metric lines")
    checkpoint_every: int = spec(500_000, low=1, doc="environment steps between checkpoints")
    seed: int = spec(0, low=0)
    updates_per_step: float = spec(1.0, low=0.0, low_open=True,
                                   doc="policy updates per environment step (paper: 1)")
    keep_checkpoints: int = spec(3, low=1)
    tensorboard: bool = spec(False)
    progress: bool = spec(True, doc="show a progress bar")
    eval_episodes: int = spec(2, low=0, doc="mean-policy episodes rolled out for the run's light export")
    max_vmapped: int = spec(0, low=0, doc="most grid points x seeds in one program of a sweep (0: a whole "
                            "group); a larger group runs as several programs, one after another")
    scan_unroll: int = spec(1, low=1, doc="iterations per trip of the compiled loop over a block (speed "
                            "only: fewer loop trips, each waiting for its predicate; 1: not unrolled)")


@dataclasses.dataclass(frozen=True)
class ReplayConfig:
    capacity: int = spec(262_144, low=1, doc="time steps (all agents of a step are one entry)")
    start_size: int = spec(131_072, low=1, doc="time steps before the first update (swarm script; Korali: = capacity)")
    refresh_every: int = spec(500, low=1, doc="policy updates between full V-tbc refreshes (amortised O(capacity))")

    def validate(self, prefix: str) -> None:
        if self.start_size > self.capacity:
            raise ConfigError(f"{prefix}.start_size: {self.start_size} is out of range; must be <= capacity ({self.capacity})")


@dataclasses.dataclass(frozen=True)
class VracerConfig:
    gamma: float = spec(0.995, low=0.0, high=1.0)
    batch_size: int = spec(128, low=1, doc="minibatch in time steps; every agent of each (paper: 128; Korali: 256)")
    cutoff: float = spec(4.0, low=1.0, low_open=True, doc="c0 of ReF-ER (paper/Korali: 4; swarm script: 5)")
    target_off_policy: float = spec(0.1, low=0.0, high=1.0, doc="D of ReF-ER")
    beta: float = spec(0.3, low=0.0, high=1.0, doc="initial beta of ReF-ER")
    annealing: float = spec(0.0, low=0.0, doc="A: eta_k = eta0/(1+A k), c_k = c0/(1+A k) (paper: 0; swarm script: 5e-8)")
    learning_rate: float = spec(1e-4, low=0.0, low_open=True)
    adam_b1: float = spec(0.9, low=0.0, high=1.0)
    adam_b2: float = spec(0.999, low=0.0, high=1.0)
    adam_eps: float = spec(1e-8, low=0.0, low_open=True)
    distribution: str = spec("clipped_normal", choices=("clipped_normal", "normal", "squashed_normal"))
    initial_std: float = spec(0.5, low=0.0, low_open=True,
                              doc="sigma0 as a fraction of the action half-range (swarm: 2 degrees = half of 4)")
    max_std: float | None = spec(None, low=0.0, low_open=True,
                                 doc="upper bound on the policy std, in initial_std's units (not in SPEC; "
                                 "none: unbounded; RESULTS session 39: a cap did not keep Walker2d's IRL gait)")
    log_rho_clip: float = spec(7.0, low=0.0, low_open=True)
    mean_penalty: float = spec(0.0, low=0.0, doc="lambda of a loss on a policy mean outside the action box "
                               "(not in SPEC; 0 = off): lambda sum_a max(0, |m - centre| / half_range - 1)^2")
    reward_scale: float = spec(1.0, low=0.0, low_open=True,
                               doc="factor on the reward that replay stores for the policy (environment, learned "
                                   "or frozen; not in SPEC; 1 = off); returns in the metrics stay unscaled. Why: "
                                   "ReF-ER's KL term does not scale with the reward, and a learned reward of "
                                   "0.02 per step leaves it dominant (RESULTS session 27)")
    reward_offset: float = spec(0.0, doc="constant added to the reward that replay stores for the policy, before "
                                "reward_scale (not in SPEC; 0 = off): a survival bonus on tasks that terminate. "
                                "Why: GCL's objective does not see a constant per step when every trajectory has "
                                "the full length, so on Walker2d the learned reward's survival bonus drifts to "
                                "~0 with 30% of steps negative, and falling costs the policy nothing; "
                                "0.5 delays the fall there, it does not stop it (RESULTS session 40)")
    value_warmup: int = spec(0, low=0,
                             doc="first policy updates that train the value only, the policy held by a full-weight "
                                 "KL to the behaviour (not in SPEC; 0 = off). Why: a cloned policy's first steps "
                                 "otherwise follow an untrained value; it tells that apart from what the learned "
                                 "reward does to the clone (RESULTS session 35)")


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    policy_width: int = spec(128, low=1)
    policy_depth: int = spec(2, low=1)
    reward_width: int = spec(64, low=1)
    reward_depth: int = spec(2, low=1)
    output_scale: float = spec(0.001, low=0.0, doc="output-layer weights are scaled by this at initialisation")
    policy_encoder: str = spec("mlp", choices=("mlp", "neighbours"),
                               doc="mlp: SPEC 3's network on the whole observation; neighbours: a shared "
                                   "per-neighbour MLP averaged over the neighbours first (swarm only)")
    reward_encoder: str = spec("mlp", choices=("mlp", "neighbours"),
                               doc="the same choice for GCL's reward network (swarm only)")
    encoder_width: int = spec(64, low=1)
    encoder_depth: int = spec(2, low=1)
    separate_value: bool = spec(False, doc="false: SPEC 3's one network for V, mean and std; true (not in SPEC): "
                                           "V from a second network of the same shape, so that the value "
                                           "loss does not move the policy's hidden layers")
    folded_bias: bool = spec(True, doc="true: each policy-value layer keeps its bias as one more kernel row "
                                       "(networks.FoldedDense; the same function, fewer kernels per gradient "
                                       "step: 57 against 65 us, 17% more updates/s at 32 environments on an "
                                       "H200, RESULTS session 54); a warm start or reward.init_policy from a "
                                       "run without it folds that run's biases. A run saved before it was the "
                                       "default (no key in its config.yaml) reads as false")


@dataclasses.dataclass(frozen=True)
class GclConfig:
    """Reward learning by guided cost learning (SPEC 5); off for forward RL."""
    enabled: bool = spec(False, doc="learn the reward from demonstrations (IMARL); false: forward RL")
    demos: str = spec("data/swarm_milling.npz", doc="demonstration file; generated first if missing (swarm)")
    demo_episodes: int = spec(50, low=1, doc="episodes to generate when the demo file is missing")
    demo_min_rotation: float = spec(0.8, low=0.0, high=1.0, doc="acceptance threshold of generated demos")
    demo_seed: int = spec(0, low=0)
    negatives: str | None = spec(None, doc="optional file of episodes of a behaviour that is not the demonstrated "
                                 "one (not in SPEC 5): extra samples of the partition function")
    negative_batch: int = spec(16, low=1, doc="M3 negative trajectories per reward update (with gcl.negatives)")
    reward_input: str = spec("state", choices=("state", "state_action"), doc="reference: the state")
    policy_reward: str = spec("own", choices=("own", "mean"),
                              doc="what replay gives each agent's policy: its own learned reward (SPEC 5) or "
                                  "the mean over the agents at that step, a shared team reward like the "
                                  "forward RL's global rotation (not in SPEC; also for reward.from)")
    reward_every: int = spec(10_000, low=1, doc="environment steps between reward updates (reference: 5000)")
    freeze_after: int | None = spec(None, low=0, doc="environment steps after which the reward stops learning "
                                    "and the policy goes on against it frozen (not in SPEC 5; RESULTS session 23); "
                                    "none: it learns to the end")
    reward_steps: int = spec(1, low=1, doc="Adam steps per reward update, each on a fresh minibatch "
                             "(SPEC 5: 1)")
    warmup_steps: int = spec(0, low=0, doc="Adam steps of the reward when GCL starts (replay at start_size, the "
                             "background set just seeded), before the policy first learns from it: the policy does "
                             "not chase an untrained reward (not in SPEC 5); 0: none, as SPEC")
    demo_batch: int = spec(16, low=1, doc="M1 demonstration trajectories per reward update")
    background_batch: int = spec(16, low=1, doc="M2 background trajectories per reward update")
    background_size: int = spec(512, low=1, doc="per-agent trajectories kept; held as size // N episodes")
    background_inserts: int = spec(1, low=1, doc="newest finished episodes (each with the current policy as its "
                                   "snapshot) entering the background set per reward update; SPEC 5 and the swarm: 1 "
                                   "(25 trajectories); with N = 1 (MuJoCo) 1 replaces a set of 512 only every 5 M "
                                   "steps (RESULTS session 26)")
    pooling: str = spec("full", choices=("full", "minibatch"),
                        doc="importance-weight pool: every distribution, or the sampled ones (reference)")
    learning_rate: float = spec(1e-4, low=0.0, low_open=True, doc="reward Adam step (reference: 1e-4 / N)")
    weight_temperature: float = spec(1.0, low=0.0, low_open=True,
                                     doc="divides log q in the importance weights; 1 is exact (SPEC 5); "
                                         "T (episode length) pools per-step geometric-mean densities")
    weight_decay: float = spec(0.0, low=0.0,
                               doc="decoupled shrink of the reward weights per update, times the learning "
                                   "rate (AdamW); 0: none, as SPEC 5")
    absorbing: bool = spec(False, doc="an absorbing state after a termination (DAC, Kostrikov et al. 2019; not in "
                           "SPEC 5): a terminated trajectory goes on to T there at a learned reward, in the "
                           "objective's returns and in the policy's value of the terminal step, so that a "
                           "termination has a learned cost; false: it ends, as SPEC 5")
    demo_level: float = spec(0.0, low=-0.5, high=0.5,
                             doc="with demo_level_weight > 0: the mean per-step reward that the anchor holds on the "
                                 "demonstrations, inside the reward's range (-0.5, 0.5)")
    demo_level_weight: float = spec(0.0, low=0.0,
                                    doc="the anchor (not in SPEC 5): the objective pays weight x T x (the "
                                        "demonstrations' mean per-step reward - demo_level)^2, so that the reward's "
                                        "level, which L cannot see once every trajectory is full length, stays put "
                                        "(RESULTS session 41); 0: off, as SPEC 5")
    adam_b1: float = spec(0.9, low=0.0, high=1.0)
    adam_b2: float = spec(0.999, low=0.0, high=1.0)
    adam_eps: float = spec(1e-8, low=0.0, low_open=True)
    refresh_chunk: int = spec(4096, low=1, doc="replay rows per chunk when replay rewards are re-evaluated")
    bc_steps: int = spec(0, low=0, doc="Adam steps of behaviour cloning on the demonstrations before training: "
                         "the policy and its observation scaling start there (not in SPEC 5; imarl_jax/bc.py); "
                         "0: the box centre, as SPEC")
    bc_batch: int = spec(256, low=1, doc="demonstrated agent steps per cloning step")
    bc_learning_rate: float = spec(1e-3, low=0.0, low_open=True)
    bc_fit_std: bool = spec(False, doc="fit the policy's std too (maximum likelihood); false: the mean only "
                            "(least squares), the std stays vracer.initial_std for exploration")


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    """Train on a frozen learned reward instead of the environment's (reward transfer)."""
    from_run: str | None = spec(None, key="from", doc="run directory whose learned reward is used")
    seed: int = spec(0, low=0, doc="which seed of that run (index into its seeds)")
    step: int | None = spec(None, low=0, doc="checkpoint step of that run (default: its latest)")
    init_policy: bool = spec(False, doc="also start the policy and its observation scaling from that seed of "
                             "that run: an IRL policy goes on against its own reward, frozen (needs the "
                             "same networks; replay, optimiser and ReF-ER start afresh)")


@dataclasses.dataclass(frozen=True)
class WarmStartConfig:
    """Continue from another run's light export (imarl_jax/warm_start.py): a run that cannot carry its
    full checkpoint (replay, background set) to the next machine goes on from its parameters."""
    from_run: str | None = spec(None, key="from", doc="run directory whose light export starts this run")
    step: int | None = spec(None, low=0, doc="which export (exports/<step>.npz; default: the latest); the run's "
                            "environment steps continue from it")
    point: int | None = spec(None, low=0, doc="which grid point of a sweep source (its rows are point-major: "
                             "RUN/grid.json lists the points); needed when the source has several")


@dataclasses.dataclass(frozen=True)
class Config:
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    replay: ReplayConfig = dataclasses.field(default_factory=ReplayConfig)
    vracer: VracerConfig = dataclasses.field(default_factory=VracerConfig)
    networks: NetworkConfig = dataclasses.field(default_factory=NetworkConfig)
    gcl: GclConfig = dataclasses.field(default_factory=GclConfig)
    reward: RewardConfig = dataclasses.field(default_factory=RewardConfig)
    warm_start: WarmStartConfig = dataclasses.field(default_factory=WarmStartConfig)

    def validate(self, prefix: str) -> None:
        for key in ("policy_encoder", "reward_encoder"):
            if getattr(self.networks, key) == "neighbours" and not getattr(self.env.make(), "neighbour_features", 0):
                raise ConfigError(f"networks.{key}: neighbours needs an observation of neighbours "
                                  f"(env swarm), not env {self.env.name}")
        if self.vracer.mean_penalty and self.vracer.distribution == "squashed_normal":
            raise ConfigError("vracer.mean_penalty: only for a mean in action units (clipped_normal or normal); "
                              "the squashed normal's mean lives before the tanh")
        if self.vracer.max_std is not None and self.vracer.max_std < self.vracer.initial_std:
            raise ConfigError(f"vracer.max_std: must be at least vracer.initial_std ({self.vracer.initial_std}), "
                              f"got {self.vracer.max_std}")
        if self.reward.init_policy and self.reward.from_run is None:
            raise ConfigError("reward.init_policy: needs reward.from (the run whose policy starts this one)")
        if self.warm_start.point is not None and self.warm_start.from_run is None:
            raise ConfigError("warm_start.point: needs warm_start.from (the sweep run whose export starts this one)")
        if self.warm_start.step is not None and self.warm_start.from_run is None:
            raise ConfigError("warm_start.step: needs warm_start.from (the run whose export starts this one)")
        if self.warm_start.from_run is not None and self.reward.init_policy:
            raise ConfigError("warm_start.from: the policy already comes from warm_start; drop reward.init_policy")
        if self.warm_start.step is not None and self.warm_start.step >= self.train.total_steps:
            raise ConfigError(f"warm_start.step: {self.warm_start.step} is out of range; must be < train.total_steps "
                              f"({self.train.total_steps})")
        if self.gcl.bc_steps and not self.gcl.enabled:
            raise ConfigError("gcl.bc_steps: behaviour cloning needs gcl.enabled: true (its demonstrations)")
        if self.gcl.enabled and self.reward.from_run is not None:
            raise ConfigError("reward.from: a frozen learned reward needs gcl.enabled: false")
        if self.gcl.enabled:
            agents = self.env.make().num_agents
            if self.gcl.background_size < agents:
                raise ConfigError(f"gcl.background_size: {self.gcl.background_size} is out of range; must be >= "
                                  f"the agents of one episode ({agents})")
            slots = self.gcl.background_size // agents
            if self.gcl.background_inserts > slots:
                raise ConfigError(f"gcl.background_inserts: {self.gcl.background_inserts} is out of range; must be "
                                  f"<= the episodes the background set holds ({slots})")
            if self.gcl.reward_every % self.train.num_envs:
                raise ConfigError(f"gcl.reward_every: {self.gcl.reward_every} must be a multiple of train.num_envs "
                                  f"({self.train.num_envs})")
            if self.replay.capacity // self.train.num_envs < self.env.make().episode_length:
                raise ConfigError("replay.capacity: must hold at least one whole episode per environment for GCL")
        usable = (self.replay.capacity // self.train.num_envs) * self.train.num_envs
        if self.replay.start_size > usable:
            raise ConfigError(f"replay.start_size: {self.replay.start_size} is out of range; must be <= "
                              f"{usable} (capacity rounded down to a multiple of train.num_envs)")
        if self.train.log_every < self.train.num_envs:
            raise ConfigError(f"train.log_every: {self.train.log_every} must be >= train.num_envs ({self.train.num_envs})")


# ----------------------------------------------------------------------------- building


def _build_env(data: Any) -> EnvConfig:
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"env: expected a mapping with a name and options, got {data!r}")
    data = dict(data)
    name = data.pop("name", "swarm")
    if not isinstance(name, str):
        raise ConfigError(f"env.name: expected a string, got {name!r}")
    params = build(envs.params_class(name), data, prefix="env")
    return EnvConfig(name=name, params=params)


def from_dict(data: Mapping[str, Any] | None) -> Config:
    data = dict(data or {})
    if not all(isinstance(k, str) for k in data):
        raise ConfigError(f"config: section names must be strings, got {list(data)}")
    env = _build_env(data.pop("env", None))
    config = build(Config, {**data, "env": env})
    return config


def to_plain(config: Config) -> dict[str, Any]:
    out = to_dict(config)
    out["env"] = {"name": config.env.name, **to_dict(config.env.params)}
    return out


def parse_override(text: str) -> tuple[list[str], Any]:
    """`section.key=value` -> (["section", "key"], value parsed as YAML)."""
    if "=" not in text:
        raise ConfigError(f"--set {text}: expected section.key=value")
    path, raw = text.split("=", 1)
    keys = path.strip().split(".")
    if not all(keys):
        raise ConfigError(f"--set {text}: expected section.key=value")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    if isinstance(value, str):
        try:  # YAML 1.1 reads 1e-4 as a string
            value = float(value)
        except ValueError:
            pass
    return keys, value


def apply_overrides(data: dict[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    data = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in data.items()}
    for text in overrides:
        keys, value = parse_override(text)
        node = data
        for i, key in enumerate(keys[:-1]):
            child = node.get(key)
            if child is None:
                child = {}
            elif not isinstance(child, Mapping):
                raise ConfigError(f"--set {text}: {'.'.join(keys[:i + 1])} is not a section")
            node[key] = dict(child)
            node = node[key]
        node[keys[-1]] = value
    return data


def read_yaml(path: str) -> dict[str, Any]:
    if not os.path.exists(path):
        raise ConfigError(f"{path}: config file not found")
    try:
        with open(path) as f:
            data = yaml.safe_load(f)
    except yaml.YAMLError as e:
        line = getattr(getattr(e, "problem_mark", None), "line", None)
        where = f" (line {line + 1})" if line is not None else ""
        raise ConfigError(f"{path}: not valid YAML{where}") from None
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: expected a mapping of sections at the top level")
    return dict(data)


def load_config(path: str | None = None, overrides: Sequence[str] = ()) -> Config:
    data = read_yaml(path or DEFAULT_CONFIG)
    return from_dict(apply_overrides(data, overrides))


# Defaults that changed. A run directory's config.yaml saved before a change lacks the key and meant the
# old value (its parameters have that shape), so only run directories (load_run_config) read these.
CHANGED_DEFAULTS: dict[tuple[str, str], Any] = {("networks", "folded_bias"): False}  # true since session 54


def with_saved_defaults(data: Mapping[str, Any]) -> dict[str, Any]:
    """`data` of a saved run config with every changed default it lacks set to the value it then had."""
    data = dict(data)
    for (section, key), old in CHANGED_DEFAULTS.items():
        values = data.get(section) or {}
        if isinstance(values, Mapping) and key not in values:
            data[section] = {**values, key: old}
    return data


def load_run_config(path: str, overrides: Sequence[str] = ()) -> Config:
    """The config a run directory was trained with: `path` is the directory or its config file."""
    if os.path.isdir(path):
        path = os.path.join(path, "config.yaml")
    return from_dict(apply_overrides(with_saved_defaults(read_yaml(path)), overrides))


def save_config(config: Config, path: str) -> None:
    with open(path, "w") as f:
        yaml.safe_dump(to_plain(config), f, sort_keys=False)


def cli_main(main: Callable[[Sequence[str] | None], Any]) -> Callable[[Sequence[str] | None], Any]:
    """Wrap a CLI entry point: `ConfigError` becomes one line on stderr and exit code 2."""
    def wrapped(argv: Sequence[str] | None = None) -> Any:
        try:
            return main(argv)
        except ConfigError as e:
            print(f"error: {e}", file=sys.stderr)
            raise SystemExit(2) from None
    wrapped.__doc__ = main.__doc__
    return wrapped
