"""Can the policy network mill at all? Behaviour cloning of the milling demonstrations.

    python benchmarks/swarm_bc.py [--demos data/swarm_milling.npz] [--config configs/swarm_irl.yaml]

Fits the config's policy network (same widths, distribution and action box) by maximum likelihood
to the demonstrations' (observation, action) pairs of single fish (the first 80% of the episodes;
observations rescaled by their own moments, as replay is), then rolls the clone out from fresh
initial states with its mean action and with sampled actions, and reports the time-averaged
rotation and polarization of those episodes. If the clone mills, the policy class and the 7-
neighbour observation can express the demonstrated behaviour, and a policy that does not mill is
a matter of learning (RL or reward), not of representation. For scale it also runs the zone
model itself from the same kind of initial states (not only the accepted, milling episodes that
the demonstrations keep), with every fish perceiving all others as usual, and restricted to the
observation's k nearest neighbours: can a rule that sees only those neighbours mill? With
`--tune-nearest K`, CMA-ES also searches SPEC's radius box for the K-neighbour rule's best mill;
with `--dagger R`, R rounds of DAgger (the zone model labels the states the clone visits) follow
the cloning, which separates what the observation cannot express from compounding errors.
Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from envs import swarm
from imarl_jax import demos, distributions, evaluate, train
from imarl_jax.config import load_config


def zone_model_rotation(env, key: jax.Array, episodes: int, nearest: int | None, zone=None) -> np.ndarray:
    """Time-averaged rotation [episodes] of the zone model (`nearest`, `zone`: see `swarm.rollout_expert`)."""
    one = lambda k: swarm.rollout_expert(env, k, zone, record=False, nearest=nearest)["rotation"].mean()  # noqa: E731
    return np.asarray(jax.jit(jax.vmap(one))(jax.random.split(key, episodes)))


def expert_labels(env, traj: dict, key: jax.Array) -> np.ndarray:
    """The zone model's actions (in the action box, as the demonstrations record them) at the
    recorded states [K, T, N, 3] of `traj`: [K, T, N, 2]."""
    def label(positions, headings, k):
        state = swarm.SwarmState(positions=positions, headings=headings, t=jnp.int32(0))
        return jnp.clip(env.expert_action(state, k), env.action_low, env.action_high)

    positions, headings = traj["positions"], traj["headings"]
    keys = jax.random.split(key, positions.shape[0] * positions.shape[1]).reshape(positions.shape[:2] + (-1,))
    return np.asarray(jax.jit(jax.vmap(jax.vmap(label)))(positions, headings, keys))


def draw(path: str, curve, num_fish: int, result: dict) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ks = [k for k, _ in curve]
    ax.boxplot([r for _, r in curve], positions=ks, widths=1.2, manage_ticks=False)
    ax.plot(ks, [r.mean() for _, r in curve], "o-", label="zone model, mean over episodes")
    ax.plot([result["num_neighbours"]], [result["clone_mean_rotation"]], "s", color="C3",
            label=f"policy network cloned from the demos ({result['num_neighbours']} neighbours)")
    ax.axhline(0.8, color="gray", ls="--", lw=1, label="milling threshold 0.8")
    ax.set_xlabel(f"nearest neighbours each fish reacts to (of {num_fish - 1})")
    ax.set_ylabel("time-averaged rotation")
    ax.set_ylim(0, 1)
    ax.set_title("Zone model restricted to the k nearest neighbours", fontsize=10)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--demos", default="data/swarm_milling.npz")
    parser.add_argument("--config", default="configs/swarm_irl.yaml")
    parser.add_argument("--steps", type=int, default=4000, help="Adam steps")
    parser.add_argument("--batch", type=int, default=4096, help="fish steps per Adam step")
    parser.add_argument("--learning-rate", type=float, default=1e-3)
    parser.add_argument("--episodes", type=int, default=10, help="rollout episodes per policy")
    parser.add_argument("--zone-episodes", type=int, default=32, help="zone-model episodes per variant")
    parser.add_argument("--zone-nearest", type=int, nargs="*", default=None, metavar="K",
                        help="zone-model variants that see K nearest neighbours (default: the observation's)")
    parser.add_argument("--tune-nearest", type=int, default=None, metavar="K",
                        help="also tune the radii by CMA-ES for the zone model that sees K nearest neighbours")
    parser.add_argument("--dagger", type=int, default=0, metavar="ROUNDS",
                        help="DAgger rounds after cloning: roll the clone out, label with the zone model, refit")
    parser.add_argument("--dagger-steps", type=int, default=2000, help="Adam steps per DAgger round")
    parser.add_argument("--figure", default=None, help="PNG: zone-model rotation against the neighbours it sees")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="config overrides, e.g. env.num_neighbours=24 (demos recorded with the same)")
    args = parser.parse_args()

    t0 = time.time()
    config = load_config(args.config, args.set)
    trainer = train.make_train(config, load_data=False)
    data = demos.load(args.demos)
    n_train = max(1, int(0.8 * data.obs.shape[0]))
    flat = lambda x, e: x[e].reshape(-1, x.shape[-1])  # noqa: E731
    obs_train, act_train = flat(data.obs, slice(0, n_train)), flat(data.actions, slice(0, n_train))
    obs_test, act_test = flat(data.obs, slice(n_train, None)), flat(data.actions, slice(n_train, None))
    scaler = train.Scaler(mean=jnp.asarray(obs_train.mean(0)), std=jnp.asarray(obs_train.std(0) + 1e-6),
                          fitted=jnp.bool_(True))
    policy = trainer.policy

    def nll(params, obs, action):
        _, mean, std = trainer.network.apply(params, scaler.apply(obs))
        return -jnp.mean(distributions.log_prob(policy.kind, action, mean, std, policy.low, policy.high))

    def mode_mse(params, obs, action):
        _, mean, _ = trainer.network.apply(params, scaler.apply(obs))
        return jnp.mean((distributions.mode(policy.kind, mean, policy.low, policy.high) - action) ** 2)

    key = jax.random.PRNGKey(args.seed)
    params = trainer.network.init(key, scaler.apply(jnp.asarray(obs_train[:1])))
    optimizer = optax.adam(args.learning_rate)
    opt_state = optimizer.init(params)

    @jax.jit
    def update(params, opt_state, obs, action):
        loss, grads = jax.value_and_grad(nll)(params, obs, action)
        updates, opt_state = optimizer.update(grads, opt_state)
        return optax.apply_updates(params, updates), opt_state, loss

    rng = np.random.default_rng(args.seed)

    def fit(params, opt_state, obs, action, steps):
        loss = jnp.nan
        for _ in range(steps):
            idx = rng.integers(0, len(obs), args.batch)
            params, opt_state, loss = update(params, opt_state, jnp.asarray(obs[idx]), jnp.asarray(action[idx]))
        return params, opt_state, loss

    params, opt_state, loss = fit(params, opt_state, obs_train, act_train, args.steps)
    test = slice(0, min(len(obs_test), 200_000))
    o, a = jnp.asarray(obs_test[test]), jnp.asarray(act_test[test])
    result = {"benchmark": "swarm_bc", "demos": args.demos, "overrides": args.set,
              "num_neighbours": config.env.params.num_neighbours, "demo_episodes": int(data.obs.shape[0]),
              "train_episodes": n_train, "adam_steps": args.steps, "batch": args.batch,
              "train_nll": float(loss), "heldout_nll": float(nll(params, o, a)),
              "heldout_mode_mse": float(mode_mse(params, o, a)),
              "action_variance": float(np.mean(np.var(act_test, axis=0))),
              "demo_rotation": float(np.mean(data.extras["rotation"])), "demo_polarization": float(np.mean(data.extras["polarization"]))}
    for sample in (False, True):
        traj = evaluate.rollout_policy(trainer, params, scaler, jax.random.PRNGKey(args.seed + 1), args.episodes,
                                       sample=sample)
        summary = evaluate.summarise(traj)
        name = "sampled" if sample else "mean"
        result[f"clone_{name}_rotation"] = summary["rotation_mean"]
        result[f"clone_{name}_rotation_min_max"] = [min(summary["rotation"]), max(summary["rotation"])]
        result[f"clone_{name}_polarization"] = summary["polarization_mean"]
    if args.dagger:
        # DAgger: label the states the clone visits with the zone model's action and refit, so
        # that the clone is not judged by the compounding errors of plain cloning alone.
        obs_all, act_all, rounds = obs_train, act_train, []
        for r in range(args.dagger):
            traj = evaluate.rollout_policy(trainer, params, scaler, jax.random.PRNGKey(args.seed + 10 + r),
                                           args.episodes, record=True)
            labels = expert_labels(trainer.env, traj, jax.random.PRNGKey(args.seed + 100 + r))
            obs_all = np.concatenate([obs_all, np.asarray(traj["obs"]).reshape(-1, obs_all.shape[1])])
            act_all = np.concatenate([act_all, labels.reshape(-1, act_all.shape[1])])
            params, opt_state, loss = fit(params, opt_state, obs_all, act_all, args.dagger_steps)
            summary = evaluate.summarise(evaluate.rollout_policy(trainer, params, scaler,
                                                                 jax.random.PRNGKey(args.seed + 1), args.episodes))
            rounds.append({"round": r + 1, "samples": int(len(obs_all)), "visited_rotation": float(np.mean(traj["rotation"])),
                           "rotation": summary["rotation_mean"], "rotation_min_max": [min(summary["rotation"]),
                                                                                      max(summary["rotation"])],
                           "polarization": summary["polarization_mean"]})
        result["dagger"] = rounds
    curve = []
    variants = [("zone_all", None)] + [(f"zone_{k}_nearest", k)
                                       for k in args.zone_nearest or [config.env.params.num_neighbours]]
    for name, nearest in variants:
        rot = zone_model_rotation(trainer.env, jax.random.PRNGKey(args.seed + 2), args.zone_episodes, nearest)
        result[f"{name}_rotation"] = float(rot.mean())
        result[f"{name}_milling_fraction"] = float(np.mean(rot > 0.8))
        if nearest is not None:
            curve.append((nearest, rot))
    if args.tune_nearest is not None:
        k = args.tune_nearest
        radii, history = demos.tune_radii(trainer.env, jax.random.PRNGKey(args.seed + 3), progress=False, nearest=k)
        zone = demos.zone_from_radii(jnp.asarray(radii), trainer.env.params.field_of_view)
        rot = zone_model_rotation(trainer.env, jax.random.PRNGKey(args.seed + 4), args.zone_episodes, k, zone)
        result[f"zone_{k}_nearest_tuned"] = {"radii_r_r_r_o_r_a": [float(radii[0]), float(radii[0] + radii[1]),
                                                                   float(radii.sum())],
                                            "cma_best_per_generation": [round(h["best"], 3) for h in history],
                                            "rotation": float(rot.mean()), "milling_fraction": float(np.mean(rot > 0.8))}
    if args.figure:
        draw(args.figure, curve, config.env.params.num_fish, result)
    result["wall_s"] = round(time.time() - t0, 1)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
