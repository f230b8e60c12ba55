"""Metric lines (JSONL, optional TensorBoard) and the progress bar of a run."""

from __future__ import annotations

import json
import math
import os

import numpy as np


def _clean(x):
    x = float(x)
    return None if (math.isnan(x) or math.isinf(x)) else x


class MetricsLogger:
    """Appends one JSON object per seed per log interval to `run_dir/metrics.jsonl`.

    `episode_log` [K, C] rows (end step, return, info...) become `episodes`: a dict of lists with
    one entry per episode finished in the interval (for running medians over episodes)."""

    def __init__(self, run_dir: str, seeds, tensorboard: bool = False, info_keys=(), labels=None):
        self.columns = ("end_step", "return", *info_keys)
        self.labels = labels or [{} for _ in seeds]  # per batch element: grid point and its values
        self.path = os.path.join(run_dir, "metrics.jsonl")
        self.seeds = list(seeds)
        self.file = open(self.path, "a")
        self.writers = None
        if tensorboard:
            from envs.schema import ConfigError
            try:
                from tensorboardX import SummaryWriter
            except ImportError:
                raise ConfigError("train.tensorboard: needs tensorboardX (pip install -e '.[tensorboard]')") from None
            self.writers = [SummaryWriter(os.path.join(run_dir, "tensorboard", f"point_{lab['point']}_seed_{s}"
                                                       if "point" in lab else f"seed_{s}"))
                            for s, lab in zip(self.seeds, self.labels)]

    def log(self, chunk_metrics: dict, wall_time: float) -> list[dict]:
        rows = []
        for i, seed in enumerate(self.seeds):
            row = {"seed": seed, **self.labels[i]}
            for key, value in chunk_metrics.items():
                v = np.asarray(value)[i]
                if key == "episode_log":
                    kept = v[np.isfinite(v[:, 0])]
                    row["episodes_detail"] = {c: [round(float(x), 6) for x in kept[:, j]]
                                              for j, c in enumerate(self.columns)}
                    row["episodes_detail"]["end_step"] = [int(x) for x in kept[:, 0]]
                    continue
                row[key] = int(v) if np.issubdtype(v.dtype, np.integer) else _clean(v)
            row["wall_time"] = round(wall_time, 3)
            rows.append(row)
            self.file.write(json.dumps(row) + "\n")
            if self.writers:
                for key, value in row.items():
                    if isinstance(value, (int, float)) and key not in ("seed", "env_steps", "point"):
                        self.writers[i].add_scalar(key, value, row["env_steps"])
        self.file.flush()
        return rows

    def close(self) -> None:
        self.file.close()
        for w in self.writers or []:
            w.close()


def _key(row: dict):
    return row.get("point"), row["seed"], row["env_steps"]


def read(run_dir: str) -> list[dict]:
    """The rows of a run, one per (grid point, seed, env step): where a run was resumed from an
    earlier checkpoint than its last logged interval (a killed job), the rows that the resumed
    run wrote again replace the first ones."""
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        rows = [json.loads(line) for line in f if line.strip()]
    latest = {_key(r): i for i, r in enumerate(rows)}
    return sorted((rows[i] for i in latest.values()), key=lambda r: (r["env_steps"], r.get("point") or 0, r["seed"]))


def truncate(run_dir: str, env_steps: int) -> float:
    """Before resuming from the checkpoint at `env_steps`: drop the rows logged after it (the
    resumed run logs those intervals again) and return the wall time of the newest row kept, so
    that `wall_time` goes on counting the run's training time across resumes."""
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        return 0.0
    with open(path) as f:
        lines = [line for line in f if line.strip()]
    kept = [line for line in lines if json.loads(line)["env_steps"] <= env_steps]
    if len(kept) < len(lines):
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            f.writelines(kept)
        os.replace(tmp, path)
    return max((json.loads(line).get("wall_time") or 0.0 for line in kept), default=0.0)


def progress_bar(total: int, initial: int, enabled: bool):
    from tqdm.auto import tqdm
    return tqdm(total=total, initial=initial, unit="step", unit_scale=True, disable=not enabled,
                dynamic_ncols=True, desc="env steps")


def postfix(rows: list[dict]) -> dict:
    """The latest return (and rotation on the swarm), averaged over seeds, for the progress bar."""
    out = {}
    for key, label in (("episode_return", "return"), ("rotation", "rotation")):
        values = [r[key] for r in rows if r.get(key) is not None]
        if values:
            out[label] = f"{np.mean(values):.3g}"
    return out
