"""Choose among trained policies with learned rewards only: a jury of every IRL seed's reward.

    python -m imarl_jax.selection --rewards runs/irl [runs/irl2 ...] --candidates runs/A runs/B ...
                                  [--episodes K] [--key 12345]
    python -m imarl_jax.selection --rewards runs/irl --candidates runs/irl@640000 runs/irl@704000 runs/irl

`RUN@STEP` (either list) reads that checkpoint of the run instead of its latest state: a run whose
policy rises and falls (RESULTS session 33's Walker2d) can be judged checkpoint by checkpoint.

Every seed of every `--candidates` run is rolled out (policy mean, K episodes, the same episode keys
for all) and its episodes are scored under every seed's learned reward of the `--rewards` runs (the
jury; a reward present twice, e.g. an IRL run and its `gcl.freeze_after` continuation, sits once;
jurors are named RUN#SEED or RUN@STEP#SEED). Rewards differ in scale and offset, so each juror's
scores become z = (R(policy) - R(demonstrations)) / (spread of R over the candidates), R being the
return per agent-trajectory; a candidate's `jury_score` is its mean z. Candidates trained on the
same learned reward (an IRL policy and the fresh or continued policies on its frozen reward, matched
by the reward's parameters) form a group, and each group's pick is its highest `jury_score`. An IRL
policy at an earlier checkpoint trained on an earlier state of its own reward: it joins the group of
its run and seed (RUN#SEED), so the checkpoints of one IRL seed compete with each other.

Why a jury and not each policy's own reward (`evaluate`'s `learned_return_mean`): one reward can
score the demonstrations, a mill and a school alike (RESULTS, session 24: the testbed's seed 12),
while the other seeds' rewards, learned from the same demonstrations, still tell them apart.
Neither uses the environment's reward; `return_mean` (and rotation on the swarm) are printed for
the reader, not used.

Prints one JSON line per candidate, then one per group with its pick; a pick's line also gives, for
a reader validating the jury on a task whose reward is known, the pick's and the group's best
`return_mean` and `rank_correlation` (Spearman) between `jury_score` and `return_mean` over the group.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from imarl_jax.config import ConfigError, cli_main, load_run_config


def reward_fingerprint(model) -> str:
    """Identity of a learned reward: a hash of its parameters and observation scaling."""
    h = hashlib.sha1()
    for leaf in jax.tree_util.tree_leaves((model.params, model.mean, model.std)):
        h.update(np.ascontiguousarray(np.asarray(leaf, np.float32)).tobytes())
    return h.hexdigest()[:12]


def parse_run(spec: str) -> tuple[str, int | None]:
    """RUN or RUN@STEP -> (run directory, checkpoint step or None for the latest state)."""
    run, at, step = spec.rpartition("@")
    if at and step.isdigit():
        return run, int(step)
    return spec, None


def load_jury(reward_runs: Sequence[str]) -> list[dict]:
    """Every seed's learned reward of the runs (RUN or RUN@STEP), duplicates (same parameters)
    once, each with the demonstrations its run learned from."""
    from imarl_jax import checkpoint, demos as demos_lib

    jury, seen = [], set()
    for spec in reward_runs:
        run, step = parse_run(spec)
        try:
            source, export = checkpoint.load_source(run, step=step)
        except ConfigError as error:  # its messages name reward.from, the key of a transfer
            raise ConfigError("--rewards: " + str(error).removeprefix("reward.from: ")) from None
        if not os.path.exists(source.gcl.demos):
            raise ConfigError(f"--rewards: {run} learned from {source.gcl.demos}, which is not here")
        demos = demos_lib.load(source.gcl.demos)
        for i, seed in enumerate(export["meta"]["seeds"]):
            model = checkpoint.frozen_reward(source, export, i)
            mark = reward_fingerprint(model)
            if mark in seen:
                continue
            seen.add(mark)
            jury.append({"run": spec, "seed": seed, "model": model, "fingerprint": mark,
                         "demo_return": agent_return(model, demos.obs, demos.actions, demos.lengths)})
    return jury


# One compile per reward network shape: the reward (a pytree) is an argument, not a constant.
_mean_return = jax.jit(lambda model, obs, actions, lengths: jnp.mean(model.returns(obs, actions, lengths)))


def agent_return(model, obs, actions, lengths=None) -> float:
    """Mean over episodes and agents of the learned return of episodes [K, T, N, ...]."""
    return float(_mean_return(model, jnp.asarray(obs), jnp.asarray(actions),
                              None if lengths is None else jnp.asarray(lengths)))


@dataclasses.dataclass(frozen=True)
class Candidate:
    """One seed's policy of a run, with its recorded episodes."""
    report: dict          # run, seed, env_steps, and for the reader return_mean (rotation_mean)
    obs: np.ndarray       # [K, T, N, D] raw observations
    actions: np.ndarray   # [K, T, N, A]
    lengths: np.ndarray   # [K] steps before the first termination
    trained_on: str | None  # fingerprint of the learned reward it trained on (None: the environment's)
    lineage: str | None = None  # RUN#SEED of an IRL policy: its own reward, whatever the checkpoint


def candidate_episodes(spec: str, episodes: int, key: int, programs: dict | None = None) -> list[Candidate]:
    """Every seed's policy of a run (RUN or RUN@STEP), rolled out in one vmapped program;
    `programs` (config -> jitted rollout) lets the checkpoints of one run share one compile."""
    from imarl_jax import evaluate

    run, step = parse_run(spec)
    config = load_run_config(run)
    indices = list(range(evaluate.seed_count(run, step)))
    trainer, params, scaler, seeds, export = evaluate.load_policies(run, indices, step=step)
    reward, per_seed = evaluate.learned_reward_of(run, trainer, export, indices)
    programs = {} if programs is None else programs
    if config not in programs:  # an MJX rollout compiles in minutes on a CPU
        programs[config] = jax.jit(jax.vmap(evaluate.make_rollout(trainer, episodes, record=True),
                                            in_axes=(0, 0, None)))
    trajs = jax.device_get(programs[config](params, scaler, jax.random.PRNGKey(key)))
    out = []
    for j, i in enumerate(indices):
        traj = jax.tree_util.tree_map(lambda x: x[j], trajs)
        alive = evaluate.alive_steps(traj["done"])
        summary = evaluate.summarise(traj)
        report = {"run": spec, "seed": seeds[i], "env_steps": int(np.asarray(export["env_steps"])[i]),
                  "return_mean": summary["return_mean"]}
        if "rotation_mean" in summary:
            report["rotation_mean"] = summary["rotation_mean"]
        trained_on = lineage = None
        if reward is not None:
            model = jax.tree_util.tree_map(lambda x: x[j], reward) if per_seed else reward
            trained_on = reward_fingerprint(model)
        elif config.gcl.enabled or config.reward.from_run is not None:
            trained_on = f"unavailable:{config.reward.from_run}"
        if config.gcl.enabled:
            lineage = f"{run}#{seeds[i]}"
        out.append(Candidate(report, traj["obs"], traj["action"], alive.sum(axis=1), trained_on, lineage))
    return out


def jury_scores(returns: np.ndarray, demo_returns: np.ndarray) -> np.ndarray:
    """returns [jurors, candidates], demo_returns [jurors] -> each candidate's mean z over jurors."""
    returns = np.asarray(returns, np.float64)
    spread = returns.std(axis=1, keepdims=True)
    spread = np.where(spread > 0, spread, 1.0)
    return ((returns - np.asarray(demo_returns, np.float64)[:, None]) / spread).mean(axis=0)


def rank_correlation(a: Sequence[float], b: Sequence[float]) -> float | None:
    """Spearman's rho (Pearson's r of the ranks, ties sharing their mean rank); None where it is
    undefined (fewer than three values, or one list constant)."""
    def ranks(x):
        x = np.asarray(x, np.float64)
        order = np.argsort(x, kind="stable")
        r = np.empty(len(x))
        r[order] = np.arange(len(x), dtype=np.float64)
        for value in np.unique(x):  # ties: their mean rank
            r[x == value] = r[x == value].mean()
        return r
    if len(a) < 3:
        return None
    ra, rb = ranks(a), ranks(b)
    if ra.std() == 0 or rb.std() == 0:
        return None
    return float(np.corrcoef(ra, rb)[0, 1])


def select(reward_runs: Sequence[str], candidate_runs: Sequence[str], episodes: int = 10,
           key: int = 12345) -> tuple[list[dict], list[dict]]:
    """(one report per candidate policy, one pick per group of candidates on the same reward)."""
    jury = load_jury(reward_runs)
    programs: dict = {}
    candidates = [c for run in candidate_runs for c in candidate_episodes(run, episodes, key, programs)]
    if len(candidates) < 2:
        raise ConfigError("--candidates: need at least two policies to choose between")
    # Groups are named after the juror's run and seed without its step, so that a transfer onto a
    # frozen reward and the IRL checkpoints of the same seed meet in one group.
    label = {m["fingerprint"]: f"{parse_run(m['run'])[0]}#{m['seed']}" for m in jury}
    returns = np.asarray([[agent_return(m["model"], c.obs, c.actions, c.lengths) for c in candidates]
                          for m in jury])
    scores = jury_scores(returns, [m["demo_return"] for m in jury])
    reports = []
    for c, candidate in enumerate(candidates):
        group = label.get(candidate.trained_on) or candidate.lineage or candidate.trained_on
        reports.append({**candidate.report, "trained_on": group,
                        "jury_score": float(scores[c]),
                        "learned_returns": {f"{m['run']}#{m['seed']}": float(returns[k, c]) for k, m in enumerate(jury)}})
    groups: dict = {}
    for report in reports:
        groups.setdefault(report["trained_on"], []).append(report)
    picks = []
    for trained_on, members in groups.items():
        best = max(members, key=lambda r: r["jury_score"])
        # For the reader who has the environment's reward (validation), not used by the pick.
        truth = [r["return_mean"] for r in members]
        picks.append({"group": trained_on, "candidates": len(members), "pick": {"run": best["run"], "seed": best["seed"]},
                      "jury_score": best["jury_score"], "pick_return_mean": best["return_mean"],
                      "best_return_mean": max(truth),
                      "rank_correlation": rank_correlation([r["jury_score"] for r in members], truth)})
    return reports, picks


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m imarl_jax.selection", description=__doc__.split("\n")[0])
    parser.add_argument("--rewards", required=True, nargs="+",
                        help="runs (RUN or RUN@STEP) whose every seed's learned reward judges")
    parser.add_argument("--candidates", required=True, nargs="+",
                        help="runs (RUN or RUN@STEP) whose every seed's policy is judged")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--key", type=int, default=12345, help="random key of the rollouts (as evaluate's)")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        raise ConfigError(f"--episodes: must be at least 1, got {args.episodes}")
    for run in [parse_run(spec)[0] for spec in [*args.rewards, *args.candidates]]:
        if not os.path.exists(os.path.join(run, "config.yaml")):
            raise ConfigError(f"{run}: not a run directory (no config.yaml)")
    reports, picks = select(args.rewards, args.candidates, args.episodes, args.key)
    for line in [*reports, *picks]:
        print(json.dumps(line), flush=True)


main = cli_main(main)

if __name__ == "__main__":
    main()
