"""Figure functions of the analysis report: plain arrays in, a matplotlib Figure out.

Nothing here reads files or knows about training states, so each figure is tested on tiny
synthetic inputs. Units: environment steps for training axes, simulation steps for episode time,
body lengths for positions (the swarm's unit of length), radians for heading changes.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")  # headless: files only
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def running_band(values: np.ndarray, window: int = 100, low: float = 10.0, high: float = 90.0):
    """Running median and [low, high] percentiles over the last `window` entries (inclusive)."""
    values = np.asarray(values, np.float64)
    median = np.empty(len(values))
    lo, hi = np.empty(len(values)), np.empty(len(values))
    for i in range(len(values)):
        recent = values[max(0, i - window + 1):i + 1]
        median[i] = np.median(recent)
        lo[i], hi[i] = np.percentile(recent, [low, high])
    return median, lo, hi


def training_curves(curves: Mapping[str, tuple[np.ndarray, np.ndarray]], ylabel: str, title: str,
                    window: int = 100, reference: float | None = None, reference_label: str = ""):
    """Per-episode values against the environment step at which each episode ended, one line per
    label (seed), as running median with an 80% band over the last `window` episodes."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for label, (steps, values) in curves.items():
        if len(values) == 0:
            continue
        median, lo, hi = running_band(values, window)
        line, = ax.plot(steps, median, label=label)
        ax.fill_between(steps, lo, hi, color=line.get_color(), alpha=0.2, linewidth=0)
    if reference is not None:
        ax.axhline(reference, color="k", linestyle="--", linewidth=1, label=reference_label)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    ax.set_title(f"{title}\n(running median, 10-90% band over the last {window} episodes)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def interval_curves(curves: Mapping[str, tuple[np.ndarray, np.ndarray]], ylabel: str, title: str):
    """One line per label of a metric logged once per interval (label -> steps, values)."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for label, (steps, values) in curves.items():
        ax.plot(steps, values, marker=".", label=label)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def demo_vs_background(curves: Mapping[str, tuple[np.ndarray, ...]]):
    """Learned-reward return per agent-trajectory of demonstration and background minibatches
    (and of the negatives, a fourth array, where the run has them), against environment steps
    (means over the reward updates of each log interval)."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for label, (steps, demo, background, *negatives) in curves.items():
        line, = ax.plot(steps, demo, label=f"{label} demonstrations")
        ax.plot(steps, background, color=line.get_color(), linestyle="--", label=f"{label} background")
        if negatives:
            ax.plot(steps, negatives[0], color=line.get_color(), linestyle=":", label=f"{label} negatives")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("learned-reward return per agent")
    ax.set_title("Demonstrations vs background under the learned reward", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return fig


def order_parameters(episodes: Sequence[tuple[str, np.ndarray, np.ndarray]]):
    """Rotation R and polarization P against time, one row per episode (label, R [T], P [T])."""
    fig, axes = plt.subplots(len(episodes), 1, figsize=(6.4, 2.1 * len(episodes)), squeeze=False)
    for ax, (label, rotation, polarization) in zip(axes[:, 0], episodes):
        t = np.arange(len(rotation))
        ax.plot(t, rotation, label="rotation R")
        ax.plot(t, polarization, label="polarization P")
        ax.set_ylim(0, 1)
        ax.set_ylabel("order parameter")
        ax.set_xlabel("time step")
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return fig


def trajectory_projections(episodes: Sequence[tuple[str, np.ndarray]]):
    """Fish trajectories projected on x-y and y-z, one row per episode (label, positions [T, N, 3])."""
    fig, axes = plt.subplots(len(episodes), 2, figsize=(7.0, 3.3 * len(episodes)), squeeze=False)
    for row, (label, positions) in zip(axes, episodes):
        for ax, (i, j, names) in zip(row, ((0, 1, "xy"), (1, 2, "yz"))):
            for fish in range(positions.shape[1]):
                ax.plot(positions[:, fish, i], positions[:, fish, j], linewidth=0.5)
            ax.plot(positions[-1, :, i], positions[-1, :, j], "k.", markersize=3)
            ax.set_xlabel(f"{names[0]} (body lengths)")
            ax.set_ylabel(f"{names[1]} (body lengths)")
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(f"{label}: {names[0]}-{names[1]}", fontsize=9)
    fig.tight_layout()
    return fig


def final_configuration(episodes: Sequence[tuple[str, np.ndarray, np.ndarray]]):
    """Final positions with headings in 3-D (label, positions [N, 3], headings [N, 3])."""
    fig = plt.figure(figsize=(4.0 * len(episodes), 4.0))
    for k, (label, positions, headings) in enumerate(episodes):
        ax = fig.add_subplot(1, len(episodes), k + 1, projection="3d")
        centred = positions - positions.mean(axis=0)
        ax.quiver(*centred.T, *headings.T, length=1.0, normalize=True, linewidth=0.8)
        ax.scatter(*centred.T, s=6, color="k")
        ax.set_xlabel("x (BL)")
        ax.set_ylabel("y (BL)")
        ax.set_zlabel("z (BL)")
        ax.set_title(label, fontsize=9)
    fig.tight_layout()
    return fig


def reward_sensitivity(delta_phi: np.ndarray, curves: Mapping[str, tuple[np.ndarray, np.ndarray]]):
    """Learned reward of a fish whose heading is rotated by delta phi about the z-axis: mean and
    +-1 std over fish, one curve per time of the episode (label -> (mean [M], std [M]))."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for label, (mean, std) in curves.items():
        line, = ax.plot(delta_phi, mean, label=label)
        ax.fill_between(delta_phi, mean - std, mean + std, color=line.get_color(), alpha=0.2, linewidth=0)
    ax.set_xlabel("heading rotation delta phi about z (rad)")
    ax.set_ylabel("learned reward")
    ax.set_title("Reward sensitivity (mean +- 1 std over fish)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def per_fish_reward(rewards: np.ndarray, t: int):
    """The learned reward of every fish at one time step (rewards [N])."""
    fig, ax = plt.subplots(figsize=(6.4, 3.2))
    ax.bar(np.arange(len(rewards)), rewards)
    ax.set_xlabel("fish index")
    ax.set_ylabel("learned reward")
    ax.set_title(f"Learned reward per fish at t = {t} (mean {np.mean(rewards):.3g}, std {np.std(rewards):.2g})",
                 fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return fig


def validation(steps: np.ndarray, env_return: np.ndarray, learned_return: np.ndarray | None,
               expert_return: float | None, title: str, window: int = 100,
               evaluations: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None):
    """MuJoCo validation: IRL environment return of the training episodes (running median, 80%
    band), the learned-reward return (on its own axis, right: its scale is the reward network's
    bound, not the task's) and the expert's return, against environment steps. `evaluations`
    (label -> checkpoint steps, mean, std) adds the policy-mean evaluations of checkpoints."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    median, lo, hi = running_band(env_return, window)
    lines = ax.plot(steps, median, label="IRL policy, training episodes (median)")
    ax.fill_between(steps, lo, hi, alpha=0.2, linewidth=0)
    # Distinct from the learned-reward line; open markers, so coinciding evaluations stay visible.
    styles = [("o", "tab:red", 4), ("s", "tab:green", 7), ("D", "tab:purple", 9), ("^", "tab:brown", 11)]
    for (label, (at, mean, std)), (marker, color, size) in zip((evaluations or {}).items(), styles):
        lines.append(ax.errorbar(at, mean, yerr=std, fmt=marker, color=color, markersize=size, markerfacecolor="none",
                                 capsize=2, label=label))
    if expert_return is not None:
        lines.append(ax.axhline(expert_return, color="k", linestyle="--", linewidth=1,
                                label="expert (environment return)"))
    if learned_return is not None:
        right = ax.twinx()
        lines += right.plot(steps, learned_return, color="tab:orange", label="IRL policy, learned-reward return")
        right.set_ylabel("learned-reward return", color="tab:orange")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("environment return")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(lines, [line.get_label() for line in lines], fontsize=8, loc="center left")
    fig.tight_layout()
    return fig


def sweep_values(key: str, values: Sequence, finals: Sequence[Sequence[float]], metric: str):
    """Final metric against one swept value: every (point, seed) as a dot, the mean as a line."""
    fig, ax = plt.subplots(figsize=(5.0, 3.6))
    numeric = all(isinstance(v, (int, float)) for v in values)
    xs = np.asarray(values, float) if numeric else np.arange(len(values))
    for x, ys in zip(xs, finals):
        ax.plot([x] * len(ys), ys, "o", color="tab:blue", alpha=0.4, markersize=4)
    ax.plot(xs, [np.mean(y) if len(y) else np.nan for y in finals], "-", color="tab:red", label="mean")
    if not numeric:
        ax.set_xticks(xs, [str(v) for v in values])
    ax.set_xlabel(key)
    ax.set_ylabel(f"final {metric}")
    ax.set_title(f"Sweep: final {metric} against {key}", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def animate(positions: np.ndarray, headings: np.ndarray, path: str, every: int = 10, fps: int = 15) -> str:
    """A GIF of one episode in 3-D (positions, headings [T, N, 3]), every `every`-th step."""
    from matplotlib.animation import FuncAnimation, PillowWriter
    frames = list(range(0, positions.shape[0], every))
    fig = plt.figure(figsize=(4.0, 4.0))
    ax = fig.add_subplot(projection="3d")

    def draw(t):
        ax.cla()
        centre = positions[t].mean(axis=0)
        p = positions[t] - centre
        ax.quiver(*p.T, *headings[t].T, length=1.0, normalize=True, linewidth=0.7)
        ax.scatter(*p.T, s=5, color="k")
        half = max(3.0, float(np.abs(p).max()))
        for setter in (ax.set_xlim, ax.set_ylim, ax.set_zlim):
            setter(-half, half)
        ax.set_xlabel("x (BL)")
        ax.set_ylabel("y (BL)")
        ax.set_zlabel("z (BL)")
        ax.set_title(f"t = {t}", fontsize=9)

    FuncAnimation(fig, draw, frames=frames).save(path, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return path
