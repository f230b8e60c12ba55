"""Hyper-parameter grids: traced values are one vmapped program, shape values separate programs.

    python -m imarl_jax.train --config configs/swarm_irl.yaml --sweep gcl.reward_every=5000,10000 \\
        --sweep vracer.learning_rate=1e-4,3e-4 --sweep networks.reward_width=32,64 --seeds 2

A grid point is one combination of the swept values. Keys in `TRACED` are leaves of the traced
`train.HParams`, so all their combinations (times the seeds) run as one batch axis of one
compiled program. Every other key changes array shapes or the program (widths, capacities, E) and
makes a group: the groups run one after another, each in its own sub-directory of the run. Some
traced keys have a static part: `gcl.reward_every` values run on the schedule of their greatest
common divisor (each point masks the updates that are not its own), the minibatch sizes
`gcl.demo_batch` / `gcl.background_batch` compile at their maximum and mask the rest, and
`vracer.mean_penalty` compiles its loss term when any point's lambda is above 0 (0 adds nothing).
`train.max_vmapped` caps the points x seeds of one program: a larger group is split into several
programs run one after another (the paper's 48-point groups need 12 per program on an 80 GB card).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
from typing import Any, Sequence

import yaml

from envs.schema import ConfigError
from imarl_jax.config import Config, apply_overrides, from_dict

TRACED = {
    "vracer.gamma", "vracer.learning_rate", "vracer.cutoff", "vracer.target_off_policy", "vracer.beta",
    "vracer.annealing", "vracer.mean_penalty", "vracer.reward_scale", "vracer.reward_offset", "vracer.value_warmup",
    "gcl.learning_rate", "gcl.weight_temperature", "gcl.reward_every", "gcl.demo_batch", "gcl.background_batch",
    "gcl.weight_decay", "gcl.demo_level", "gcl.demo_level_weight",
}
# Traced keys whose static config value must cover every point of a group.
_STATIC_COVER = {"gcl.reward_every": lambda values: math.gcd(*map(int, values)),
                 "gcl.demo_batch": lambda values: max(map(int, values)),
                 "gcl.background_batch": lambda values: max(map(int, values)),
                 "vracer.mean_penalty": max}  # the group's loss has the term if any point uses it


@dataclasses.dataclass(frozen=True)
class Group:
    """One compiled program: the static overrides, its config and its traced grid points."""
    name: str
    static: dict
    config: Config
    points: list            # [{key: value}] traced values of each grid point
    point_configs: list     # the full config of each point (validated, for its HParams)


def parse_sweeps(texts: Sequence[str]) -> dict[str, list]:
    """`--sweep key=v1,v2,...` (repeatable) -> {key: [values]} with YAML-parsed values."""
    grid: dict[str, list] = {}
    for text in texts:
        if "=" not in text:
            raise ConfigError(f"--sweep {text}: expected section.key=value1,value2,...")
        key, raw = text.split("=", 1)
        key = key.strip()
        if key in grid:
            raise ConfigError(f"--sweep {key}: given twice")
        values = []
        for item in raw.split(","):
            try:
                value = yaml.safe_load(item)
            except yaml.YAMLError:
                value = item
            if isinstance(value, str):
                try:
                    value = float(value)
                except ValueError:
                    pass
            values.append(value)
        if not values or raw.strip() == "":
            raise ConfigError(f"--sweep {key}: no values")
        grid[key] = values
    return grid


def grid_from_config(section: Any) -> dict[str, list]:
    """The optional top-level `sweep:` mapping of a config file: {section.key: [values]}."""
    if section is None:
        return {}
    if not isinstance(section, dict) or not all(isinstance(v, list) and v for v in section.values()):
        raise ConfigError("sweep: expected a mapping of section.key to a non-empty list of values")
    return {str(k): list(v) for k, v in section.items()}


def override(key: str, value: Any) -> str:
    """One `--set` text that sets `key` to `value` exactly (JSON is valid YAML)."""
    return f"{key}={json.dumps(value)}"


def plan(data: dict, grid: dict[str, list], num_seeds: int = 1) -> list[Group]:
    """Split a grid into groups of one program each; every point's config is validated here,
    before anything compiles. A group with more than `train.max_vmapped` points x seeds runs as
    several programs of at most that many, one after another (memory: one card holds only so many
    replays)."""
    if "env.name" in grid:
        raise ConfigError("--sweep env.name: sweep one environment at a time")
    traced = {k: v for k, v in grid.items() if k in TRACED}
    static = {k: v for k, v in grid.items() if k not in TRACED}
    groups = []
    for combo in itertools.product(*static.values()) if static else [()]:
        fixed = dict(zip(static, combo))
        all_points = [dict(zip(traced, c)) for c in itertools.product(*traced.values())] if traced else [{}]
        all_configs = [from_dict(apply_overrides(data, [override(k, v) for k, v in {**fixed, **p}.items()]))
                       for p in all_points]
        limit = all_configs[0].train.max_vmapped
        per_program = len(all_points) if limit == 0 else max(1, limit // num_seeds)
        chunks = range(0, len(all_points), per_program)
        for start in chunks:
            points, point_configs = all_points[start:start + per_program], all_configs[start:start + per_program]
            cover = {k: _STATIC_COVER[k]([p[k] for p in points]) for k in traced if k in _STATIC_COVER}
            config = from_dict(apply_overrides(data, [override(k, v) for k, v in {**fixed, **cover}.items()]))
            name = f"group_{len(groups)}" if static or len(chunks) > 1 else "."
            groups.append(Group(name=name, static=fixed, config=config, points=points, point_configs=point_configs))
    return groups


def save_plan(run_dir: str, groups: list[Group], grid: dict[str, list], num_seeds: int = 1) -> None:
    """`sweep.json`: the grid, every group and point, and the seeds per point (a resume starts
    the groups that never ran with as many)."""
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "sweep.json"), "w") as f:
        json.dump({"grid": grid, "seeds": num_seeds,
                   "groups": [{"dir": g.name, "static": g.static, "points": g.points} for g in groups]}, f, indent=1)
