"""Where one V-RACER policy update's time goes: microseconds per update of variants, one JSON line each.

    python benchmarks/update_cost.py [--config configs/swarm_rl.yaml] [--updates 2000]
                                     [--variants update no_write_back ...] [--set k=v ...]

Fills replay past a small start size, then times a compiled loop of `--updates` policy updates of
one seed, nothing else in it (no environment step, no replay insert), for each variant:
- `update`: `vracer.update` with its loss summed (training's last update of each iteration);
- `update_no_loss`: `vracer.update` without (training's other updates; session 55);
- `unroll8`: the same loop unrolled 8 updates per trip (what a loop trip costs on a GPU);
- `no_write_back`: sample, loss, gradient and Adam, no write-back to replay;
- `fixed_batch`: loss, gradient and Adam on one batch sampled before the loop (no replay access);
- `adam_only`: the Adam step on a gradient made from the parameters (no network);
- `flat_update`, `flat_fixed_batch`: `update` and `fixed_batch` with Adam over one flat vector of
  all parameters (`optax.flatten`: one fused Adam instead of one per parameter array).
Candidates for fewer kernels in the gradient step (session 52's HLO: 33), each on `fixed_batch`,
the same loss and gradient with the parameters held otherwise (`representations` below):
- `fixed_batch_no_loss`: the loss's sum not used (XLA drops it: what summing it only at log
  intervals would save);
- `fixed_batch_flat_params`: the parameters held as one flat vector from step to step (sliced for
  the layers inside the step), so Adam is one fusion and no concatenation of the moments is needed;
- `fixed_batch_folded_bias`: each layer's bias stored as one more row of its weight matrix and a
  constant-one column added to its input, so the weight-gradient gemm also gives the bias gradient;
- `fixed_batch_flat_folded`: both.
The network is the config's: folded by default since session 54 (`--set networks.folded_bias=false`
times every variant, training's `update` included, with the plain one, as in sessions 50-53); the
two folded variants above fold a plain network's parameters, and leave a folded one as it is.
The differences between variants bound what each part costs. Run it from two checkouts on one
card to compare two versions of the update (session 50: replay fields packed or not).
"""

import argparse
import functools
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import jax.flatten_util  # noqa: E402
import optax  # noqa: E402
from flax import traverse_util  # noqa: E402

import iteration_cost  # noqa: E402
from imarl_jax import config as cfg  # noqa: E402
from imarl_jax import networks, replay, vracer  # noqa: E402

VARIANTS = ("update", "update_no_loss", "unroll8", "no_write_back", "fixed_batch", "adam_only", "flat_update", "flat_fixed_batch",
            "fixed_batch_no_loss", "fixed_batch_flat_params", "fixed_batch_folded_bias", "fixed_batch_flat_folded")
REPRESENTED = {"fixed_batch_flat_params": (True, False), "fixed_batch_folded_bias": (False, True),
               "fixed_batch_flat_folded": (True, True)}   # variant: (flat, folded)


def representations(policy: vracer.Policy, params, obs_dim: int, flat: bool, folded: bool):
    """(initial parameters, Policy whose apply reads them) holding the policy-value network's
    parameters flat and/or with folded biases (`networks.folded_bias`, the library's FoldedDense);
    the function computed is the same."""
    apply = policy.apply
    if folded:
        network = policy.apply.__self__.clone(folded_bias=True)   # the bound flax module, folded
        flat_params = traverse_util.flatten_dict(params, sep="/")
        shapes = {k: v.shape for k, v in traverse_util.flatten_dict(
            jax.eval_shape(network.init, jax.random.PRNGKey(0), jnp.zeros((1, obs_dim))), sep="/").items()}
        params = traverse_util.unflatten_dict(
            {k: jnp.asarray(v) for k, v in networks.fold_biases(flat_params, shapes).items()}, sep="/")
        apply = network.apply
    if flat:
        params, unravel = jax.flatten_util.ravel_pytree(params)
        inner_apply = apply
        apply = lambda q, obs: inner_apply(unravel(q), obs)  # noqa: E731
    return params, policy.replace(apply=apply)


def make_loop(variant: str, trainer, hp, num_updates: int, batch0, optimizer, policy=None):
    b = trainer.config.vracer.batch_size
    cfg_v = trainer.config.vracer
    policy = policy or trainer.policy

    def learn_step(params, opt, refer, batch):
        return vracer.gradient_step(params, opt, refer, batch, hp, policy, optimizer, cfg_v.log_rho_clip)

    def body(i, carry):
        params, opt, mem, refer, loss_sum = carry
        key = jax.random.fold_in(jax.random.PRNGKey(7), i)
        if variant in ("update", "unroll8", "flat_update", "update_no_loss"):
            with_loss = variant != "update_no_loss"
            params, opt, mem, refer, loss = vracer.update(params, opt, mem, refer, replay.draw(mem, key, b), hp,
                                                          trainer.policy, optimizer, cfg_v.log_rho_clip, with_loss)
            loss = jnp.float32(0) if loss is None else loss
        elif variant == "no_write_back":
            batch = replay.sample(mem, key, b)
            params, opt, loss, _ = learn_step(params, opt, refer, batch)
            refer = vracer.next_refer(refer, hp, mem)
        elif variant in ("fixed_batch", "flat_fixed_batch") or variant in REPRESENTED:
            params, opt, loss, _ = learn_step(params, opt, refer, batch0)
            refer = vracer.next_refer(refer, hp, mem)
        elif variant == "fixed_batch_no_loss":
            params, opt, _, _ = learn_step(params, opt, refer, batch0)
            refer = vracer.next_refer(refer, hp, mem)
            loss = jnp.float32(0)
        elif variant == "adam_only":
            grads = jax.tree_util.tree_map(lambda p: 1e-3 * p + i.astype(jnp.float32), params)
            direction, opt = optimizer.update(grads, opt, params)
            params = jax.tree_util.tree_map(lambda p, d: p - refer.learning_rate * d, params, direction)
            loss = jnp.float32(0)
        return params, opt, mem, refer, loss_sum + loss

    unroll = 8 if variant == "unroll8" else 1

    # replay donated: otherwise the loop copies the whole input replay once per call (1.3 GB: a few
    # ms per update on the CPU for a short loop)
    @functools.partial(jax.jit, donate_argnums=(2,))
    def loop(params, opt, mem, refer):
        return jax.lax.fori_loop(0, num_updates, body, (params, opt, mem, refer, jnp.float32(0)),
                                 unroll=unroll)
    return loop


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/swarm_rl.yaml")
    parser.add_argument("--updates", type=int, default=2000)
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    parser.add_argument("--set", action="append", default=[])
    args = parser.parse_args(argv)
    config, trainer, hp, demos, state, first, n, advance = iteration_cost.prepare(
        args.config, args.set, 1, 1, "learn")
    state, _ = advance(state, hp, jnp.int32(first), demos)   # a few updates in: a realistic replay
    state = jax.tree_util.tree_map(lambda x: x[0], state)     # one seed, unbatched
    hp = hp.vracer if hasattr(hp, "vracer") else hp
    hp = jax.tree_util.tree_map(lambda x: x[0] if getattr(x, "ndim", 0) else x, hp)
    mem = state.replay
    batch0 = replay.sample(mem, jax.random.PRNGKey(3), config.vracer.batch_size)
    losses = {}
    flat = optax.flatten(vracer.make_optimizer(config.vracer))
    for variant in args.variants:
        optimizer, opt, params, policy = trainer.optimizer, state.policy_opt, state.policy_params, trainer.policy
        if variant.startswith("flat_"):
            optimizer, opt = flat, flat.init(state.policy_params)  # fresh moments: a speed figure only
        if variant in REPRESENTED:
            params, policy = representations(trainer.policy, params, trainer.env.obs_dim, *REPRESENTED[variant])
            opt = optimizer.init(params)                           # fresh moments, as flat_*
        loop = make_loop(variant, trainer, hp, args.updates, batch0, optimizer, policy)
        copy = jax.block_until_ready(jax.tree_util.tree_map(jnp.copy, mem))
        start = time.perf_counter()
        out = jax.block_until_ready(loop(params, opt, copy, state.refer))
        compile_s = time.perf_counter() - start
        copy = jax.block_until_ready(jax.tree_util.tree_map(jnp.copy, mem))
        start = time.perf_counter()
        out = jax.block_until_ready(loop(params, opt, copy, state.refer))
        wall = time.perf_counter() - start
        losses[variant] = float(out[-1])
        record = {"benchmark": "update_cost", "config": args.config, "variant": variant, "updates": args.updates,
                  "us_per_update": 1e6 * wall / args.updates, "updates_per_s": args.updates / wall,
                  "compile_and_first_call_s": compile_s, "loss_sum": losses[variant],
                  "device": getattr(jax.devices()[0], "device_kind", "cpu"), "jax": jax.__version__,
                  "xla_flags": os.environ.get("XLA_FLAGS", "")}
        print(json.dumps(record), flush=True)


main = cfg.cli_main(main)  # a bad --set: one line, exit code 2

if __name__ == "__main__":
    main()
