"""The networks: the neighbour encoder's symmetry and its place in the policy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import swarm
from flax import traverse_util
from imarl_jax import config as cfg
from imarl_jax import distributions, networks, train


def test_neighbour_encoder_is_a_shared_network_averaged_over_neighbours():
    k, f = 6, 5
    obs = jax.random.normal(jax.random.PRNGKey(0), (3, f * k))   # feature-major: [f1 x k, f2 x k, ...]
    encoder = networks.NeighbourEncoder(features=f, widths=(8, 4))
    params = encoder.init(jax.random.PRNGKey(1), obs)
    out = encoder.apply(params, obs)
    assert out.shape == (3, 4)
    # Permuting the neighbours (the same permutation in every feature block) changes nothing.
    perm = np.array([3, 0, 5, 1, 4, 2])
    shuffled = obs.reshape(3, f, k)[:, :, perm].reshape(3, f * k)
    np.testing.assert_allclose(encoder.apply(params, shuffled), out, rtol=1e-6, atol=1e-6)
    # It is the mean of one MLP applied to each neighbour's f features.
    mlp = networks.MLP((8, 4))
    per_neighbour = np.asarray(obs).reshape(3, f, k).transpose(0, 2, 1)
    expected = np.mean([mlp.apply({"params": params["params"]["MLP_0"]}, per_neighbour[:, j]) for j in range(k)], axis=0)
    np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-6)


def test_the_policy_config_switch_builds_the_encoder_into_the_policy():
    config = cfg.from_dict({"env": {"name": "swarm", "num_fish": 6, "num_neighbours": 3},
                            "networks": {"policy_encoder": "neighbours", "encoder_width": 16, "encoder_depth": 1}})
    trainer = train.make_train(config, load_data=False)
    env = trainer.env
    assert isinstance(env, swarm.SwarmEnv) and trainer.network.neighbour_features == env.neighbour_features == 5
    obs = jnp.zeros((env.num_agents, env.obs_dim))
    params = trainer.network.init(jax.random.PRNGKey(0), obs)
    assert params["params"]["NeighbourEncoder_0"]["MLP_0"]["Dense_0"]["kernel"].shape == (5 + 1, 16)  # the bias row (networks.folded_bias)
    value, mean, std = trainer.network.apply(params, obs)
    assert value.shape == (6,) and mean.shape == std.shape == (6, 2)
    plain = train.make_train(cfg.from_dict({"env": {"name": "swarm", "num_fish": 6, "num_neighbours": 3}}), load_data=False)
    assert plain.network.neighbour_features == 0  # SPEC 3's network by default


def test_the_reward_encoder_switch_is_symmetric_in_the_neighbours_and_keeps_the_action():
    config = cfg.from_dict({"env": {"name": "swarm", "num_fish": 6, "num_neighbours": 3},
                            "gcl": {"reward_input": "state_action"},
                            "networks": {"reward_encoder": "neighbours", "encoder_width": 16, "encoder_depth": 1}})
    network = train.make_reward_network(config)
    env = config.env.make()
    assert network.neighbour_features == 5 and network.encoded_dim == env.obs_dim == 15
    obs = jax.random.normal(jax.random.PRNGKey(0), (4, env.obs_dim))
    action = jax.random.normal(jax.random.PRNGKey(1), (4, env.act_dim))
    x = jnp.concatenate([obs, action], axis=-1)
    params = network.init(jax.random.PRNGKey(2), x)
    assert params["params"]["NeighbourEncoder_0"]["MLP_0"]["Dense_0"]["kernel"].shape == (5, 16)
    assert params["params"]["MLP_0"]["Dense_0"]["kernel"].shape == (16 + env.act_dim, 64)
    # Large output weights, so the test sees more than the ~0 initial reward.
    params = jax.tree_util.tree_map(lambda p: 300.0 * p if p.ndim == 2 and p.shape[-1] == 1 else p, params)
    r = network.apply(params, x)
    assert r.shape == (4,) and float(jnp.std(r)) > 1e-3 and bool(jnp.all(jnp.abs(r) < 0.5))
    shuffled = jnp.concatenate([obs.reshape(4, 5, 3)[:, :, jnp.array([2, 0, 1])].reshape(4, 15), action], -1)
    np.testing.assert_allclose(network.apply(params, shuffled), r, rtol=1e-5, atol=1e-6)
    other_action = jnp.concatenate([obs, action + 1.0], axis=-1)
    assert float(jnp.max(jnp.abs(network.apply(params, other_action) - r))) > 1e-4
    assert train.make_reward_network(cfg.from_dict({})).neighbour_features == 0  # SPEC 5's MLP by default


@pytest.mark.parametrize("kind", ["clipped_normal", "squashed_normal"])
def test_the_initial_policy_explores_sigma0_half_widths_in_any_box(kind):
    """SPEC 3: the initial std is sigma0 (swarm: 2 degrees, half the bound). The squashed normal's
    std lives before the tanh: scaled by the half-width too it explored 14 times less on the swarm."""
    config = cfg.from_dict({"env": {"name": "swarm", "num_fish": 6, "num_neighbours": 3},
                            "vracer": {"distribution": kind, "initial_std": 0.5}})
    trainer = train.make_train(config, load_data=False)
    env, policy = trainer.env, trainer.policy
    obs = jax.random.normal(jax.random.PRNGKey(0), (env.num_agents, env.obs_dim))
    params = trainer.network.init(jax.random.PRNGKey(1), obs)
    _, mean, std = trainer.network.apply(params, obs)
    keys = jax.random.split(jax.random.PRNGKey(2), 4000)
    actions = jax.vmap(lambda k: distributions.sample(kind, k, mean, std, policy.low, policy.high))(keys)
    half_range = 0.5 * (env.action_high - env.action_low)
    spread = float(jnp.std(actions)) / half_range
    assert 0.38 < spread < 0.52, spread  # 0.5 less what clipping or tanh takes off
    np.testing.assert_allclose(float(jnp.mean(actions)) / half_range, 0.0, atol=0.02)


def test_max_std_caps_the_policy_std_and_leaves_it_alone_below_the_cap():
    """`vracer.max_std` (in initial_std's units, so times the half-range on MuJoCo's box): a std
    head driven far up stops at the cap, mean and value untouched; below it nothing changes."""
    base = {"env": {"name": "swarm", "num_fish": 6, "num_neighbours": 3}, "vracer": {"initial_std": 0.5}}
    capped = cfg.from_dict({**base, "vracer": {"initial_std": 0.5, "max_std": 0.8}})
    free, cap = train.make_train(cfg.from_dict(base), load_data=False), train.make_train(capped, load_data=False)
    env = free.env
    obs = jax.random.normal(jax.random.PRNGKey(0), (env.num_agents, env.obs_dim))
    params = free.network.init(jax.random.PRNGKey(1), obs)
    half_range = 0.5 * (env.action_high - env.action_low)
    v0, m0, s0 = free.network.apply(params, obs)
    v1, m1, s1 = cap.network.apply(params, obs)
    np.testing.assert_array_equal(s1, s0)  # at initialisation the std is sigma0, under the cap
    big = jax.tree_util.tree_map(lambda p: 1e4 * p, params)  # x large: the uncapped std grows ~linearly
    _, m0, s0 = free.network.apply(big, obs)
    v1, m1, s1 = cap.network.apply(big, obs)
    assert float(jnp.max(s0)) > 2 * 0.8 * half_range
    np.testing.assert_allclose(s1, np.minimum(np.asarray(s0), 0.8 * half_range), rtol=1e-6)
    np.testing.assert_array_equal(m1, m0)
    with pytest.raises(cfg.ConfigError, match="vracer.max_std: must be at least vracer.initial_std"):
        cfg.from_dict({"vracer": {"initial_std": 0.5, "max_std": 0.2}})


@pytest.mark.parametrize("encoder", ["mlp", "neighbours"])
def test_separate_value_keeps_the_value_loss_off_the_policy_layers(encoder):
    """`networks.separate_value`: V comes from its own layers, so a value loss has a zero gradient on
    every parameter that sets the mean and std, and a policy loss none on V's; the default keeps
    SPEC 3's single network (the value gradient reaches the shared layers)."""
    base = {"env": {"name": "swarm", "num_fish": 6, "num_neighbours": 3},
            "networks": {"policy_encoder": encoder}}
    shared = train.make_train(cfg.from_dict(base), load_data=False)
    split = train.make_train(cfg.from_dict({**base, "networks": {**base["networks"], "separate_value": True}}),
                             load_data=False)
    env = shared.env
    obs = jax.random.normal(jax.random.PRNGKey(0), (env.num_agents, env.obs_dim))
    flat = lambda tree: traverse_util.flatten_dict(tree["params"], sep="/")  # noqa: E731

    def grads(network, params, part):
        def loss(p):
            value, mean, std = network.apply(p, obs)
            return jnp.sum(value ** 2) if part == "value" else jnp.sum(mean ** 2 + std ** 2)
        return flat(jax.grad(loss)(params))

    params = split.network.init(jax.random.PRNGKey(1), obs)
    value_grads, policy_grads = grads(split.network, params, "value"), grads(split.network, params, "policy")
    value_side = {k for k in value_grads if k.split("/")[0] in ("value_encoder", "value_mlp", "value_head")}
    assert value_side and value_side != set(value_grads)
    assert {k.split("/")[0] for k in value_side} == ({"value_mlp", "value_head"} if encoder == "mlp"
                                                     else {"value_encoder", "value_mlp", "value_head"})
    for k, g in value_grads.items():
        assert (float(jnp.max(jnp.abs(g))) > 0) == (k in value_side), k
    for k, g in policy_grads.items():
        assert (float(jnp.max(jnp.abs(g))) > 0) == (k not in value_side), k
    value, mean, std = split.network.apply(params, obs)
    assert value.shape == (env.num_agents,) and mean.shape == std.shape == (env.num_agents, env.act_dim)
    # SPEC's single network: the value loss moves the shared hidden layers
    shared_params = shared.network.init(jax.random.PRNGKey(1), obs)
    shared_value_grads = grads(shared.network, shared_params, "value")
    hidden = [k for k in shared_value_grads if k.startswith("MLP_0/")]
    assert hidden and all(float(jnp.max(jnp.abs(shared_value_grads[k]))) > 0 for k in hidden)


def test_folded_dense_against_float64():
    rng = np.random.default_rng(0)
    x, w, b = rng.normal(size=(4, 3, 6)), rng.normal(size=(6, 5)), rng.normal(size=5)
    kernel = np.concatenate([w, b[None]], axis=0).astype(np.float32)
    out = networks.FoldedDense(5).apply({"params": {"kernel": kernel}}, x.astype(np.float32))
    np.testing.assert_allclose(np.asarray(out, np.float64), x @ w + b, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("kw", [{}, {"neighbour_features": 5}, {"neighbour_features": 5, "separate_value": True}])
def test_folded_bias_is_the_same_network_with_the_same_start_and_gradient(kw):
    """networks.folded_bias: the same initial values (bias row 0) and, with any parameters folded
    by `fold_biases` (a warm start from a run without it), the same outputs and gradients."""
    obs = jax.random.normal(jax.random.PRNGKey(1), (7, 35))
    make = lambda fold: networks.PolicyValue(act_dim=2, action_low=-1.0, action_high=1.0, initial_std=0.3,  # noqa: E731
                                             folded_bias=fold, **kw)
    plain, folded = make(False), make(True)
    flat = lambda tree: traverse_util.flatten_dict(tree, sep="/")  # noqa: E731
    shapes = {k: v.shape for k, v in flat(folded.init(jax.random.PRNGKey(0), obs)).items()}
    fold = lambda tree: traverse_util.unflatten_dict(networks.fold_biases(flat(tree), shapes), sep="/")  # noqa: E731
    start = fold(plain.init(jax.random.PRNGKey(0), obs))
    for key, value in flat(folded.init(jax.random.PRNGKey(0), obs)).items():
        np.testing.assert_array_equal(flat(start)[key], value)
    leaves, treedef = jax.tree_util.tree_flatten(plain.init(jax.random.PRNGKey(0), obs))
    keys = jax.random.split(jax.random.PRNGKey(2), len(leaves))
    params = treedef.unflatten([0.3 * jax.random.normal(k, x.shape) for k, x in zip(keys, leaves)])
    for a, b in zip(plain.apply(params, obs), folded.apply(fold(params), obs)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    loss = lambda net: lambda p: sum(jnp.sum(jnp.sin(y)) for y in net.apply(p, obs))  # noqa: E731
    want = fold(jax.grad(loss(plain))(params))
    got = jax.grad(loss(folded))(fold(params))
    for key, value in flat(want).items():
        np.testing.assert_allclose(flat(got)[key], value, rtol=1e-4, atol=1e-5)  # float32 sums in another order
