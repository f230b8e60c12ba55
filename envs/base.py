"""The environment interface and the registry behind `envs.make`.

Every environment is an immutable (hashable) object whose methods are pure functions of explicit
state and keys, so they can be jitted, vmapped and passed to `jax.jit` as static arguments:

    state, obs = env.reset(key)
    state, obs, reward, terminated, truncated, info = env.step(state, action, key)
    obs = env.observe(state)

Per-agent arrays have a leading agent axis `[N, ...]` (N = 1 for single-agent tasks); `reward`,
`terminated` and `truncated` are `[N]`. Episodes are truncated at `episode_length` steps; resetting
is the caller's job, so the real final observation of a truncated episode is always available.
`fixed_length` says that no episode ever terminates early: every episode started by `reset` ends
truncated after exactly `episode_length` steps (the trainer then resets on a schedule).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Protocol

import jax

from envs.schema import ConfigError, build


class Environment(Protocol):
    name: str
    num_agents: int
    obs_dim: int
    act_dim: int
    action_low: float
    action_high: float
    episode_length: int
    fixed_length: bool

    def reset(self, key: jax.Array) -> tuple[Any, jax.Array]: ...

    def step(self, state: Any, action: jax.Array, key: jax.Array) -> tuple: ...

    def observe(self, state: Any) -> jax.Array: ...


_REGISTRY: dict[str, tuple[type, Callable[[Any], Environment]]] = {}


def register(name: str, params_cls: type, factory: Callable[[Any], Environment]) -> None:
    """Register an environment: its validated parameter class and a constructor taking them."""
    _REGISTRY[name] = (params_cls, factory)


def registered() -> list[str]:
    _load_builtin()
    return sorted(_REGISTRY)


def params_class(name: str) -> type:
    _load_builtin()
    if name not in _REGISTRY:
        raise ConfigError(f"env.name: unknown environment {name!r}; choose one of {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name][0]


def make(name: str, **overrides: Any) -> Environment:
    """Build a registered environment; bad names or overrides raise `ConfigError` naming the key."""
    params_cls = params_class(name)
    params = build(params_cls, overrides, prefix="env")
    return _REGISTRY[name][1](params)


def make_from_params(name: str, params: Any) -> Environment:
    params_class(name)
    return _REGISTRY[name][1](params)


def default_params(name: str) -> Any:
    return params_class(name)()


def params_dict(env: Environment) -> dict[str, Any]:
    return dataclasses.asdict(env.params)  # type: ignore[attr-defined]


def _load_builtin() -> None:
    # Imported lazily so that `import envs` stays cheap; MuJoCo itself is only imported when a
    # MuJoCo task is built, so it stays optional.
    from envs import mjx_locomotion, swarm  # noqa: F401  (each registers itself on first import)
