"""Typed, validated parameter dataclasses shared by environments and configs.

A parameter class is a frozen dataclass whose fields are declared with `spec(...)`. `build`
turns a plain mapping (from YAML or keyword overrides) into an instance and raises `ConfigError`
with one line naming the offending key and what is allowed. This lives on the lowest floor so
that `envs` can validate its own options without importing `imarl_jax`.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, Mapping


class ConfigError(ValueError):
    """A bad key, type or value in a config, an override or a data file (one line, exit 2)."""


def spec(default: Any = dataclasses.MISSING, *, low: float | None = None, high: float | None = None,
         choices: tuple | None = None, low_open: bool = False, doc: str = "", key: str | None = None) -> Any:
    """Declare a field with its allowed range or choices; `doc` says why the default is what it is;
    `key` is the name in YAML when it differs from the field's (`from` is a Python keyword)."""
    metadata = {"low": low, "high": high, "choices": choices, "low_open": low_open, "doc": doc, "key": key}
    if isinstance(default, (list, dict, set)):
        raise TypeError("use tuples for sequence defaults (parameter classes are frozen)")
    return dataclasses.field(default=default, metadata=metadata)


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _resolved_hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _check_value(key: str, tp: Any, value: Any, meta: Mapping[str, Any]) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _check_value(key, inner[0], value, meta)
        raise ConfigError(f"{key}: unsupported union type {tp}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        elem = args[0] if args else Any
        return tuple(_check_value(f"{key}[{i}]", elem, v, meta) for i, v in enumerate(value))
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a mapping of {_type_name(tp)} keys, got {value!r}")
        return build(tp, value, prefix=key)
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value:
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        value = int(value)
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        value = float(value)
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(f"{key}: {value!r} is not allowed; choose one of {', '.join(map(str, choices))}")
    low, high = meta.get("low"), meta.get("high")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if value != value:
            raise ConfigError(f"{key}: NaN is not allowed")
        if low is not None and (value < low or (meta.get("low_open") and value == low)):
            relation = ">" if meta.get("low_open") else ">="
            raise ConfigError(f"{key}: {value!r} is out of range; must be {relation} {low}"
                              + (f" and <= {high}" if high is not None else ""))
        if high is not None and value > high:
            raise ConfigError(f"{key}: {value!r} is out of range; must be <= {high}"
                              + (f" and >= {low}" if low is not None else ""))
    return value


def _key_of(f: dataclasses.Field) -> str:
    return f.metadata.get("key") or f.name


def build(cls: type, data: Mapping[str, Any] | None, prefix: str = "") -> Any:
    """Validate `data` against the parameter dataclass `cls` and return an instance."""
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise ConfigError(f"{prefix or cls.__name__}: expected a mapping, got {data!r}")
    hints = _resolved_hints(cls)
    fields = {_key_of(f): f for f in dataclasses.fields(cls)}
    for key in data:
        if key not in fields:
            where = f"{prefix}.{key}" if prefix else str(key)
            raise ConfigError(f"{where}: unknown key; allowed: {', '.join(sorted(fields))}")
    values = {}
    for name, f in fields.items():
        key = f"{prefix}.{name}" if prefix else name
        if name in data:
            values[f.name] = _check_value(key, hints[f.name], data[name], f.metadata)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            if dataclasses.is_dataclass(hints[f.name]):
                values[f.name] = build(hints[f.name], {}, prefix=key)
            else:
                raise ConfigError(f"{key}: required key is missing")
    instance = cls(**values)
    check = getattr(instance, "validate", None)
    if check is not None:
        check(prefix)
    return instance


def to_dict(instance: Any) -> dict[str, Any]:
    """Plain nested dict (tuples become lists) for YAML/JSON output."""
    def convert(value: Any) -> Any:
        if dataclasses.is_dataclass(value):
            return {_key_of(f): convert(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, tuple):
            return [convert(v) for v in value]
        return value
    return convert(instance)
