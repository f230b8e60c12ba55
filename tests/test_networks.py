"""The networks: the neighbour encoder's symmetry and its place in the policy."""

import jax
import jax.numpy as jnp
import numpy as np

from envs import swarm
from imarl_jax import config as cfg
from imarl_jax import networks, train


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
    assert params["params"]["NeighbourEncoder_0"]["MLP_0"]["Dense_0"]["kernel"].shape == (5, 16)
    value, mean, std = trainer.network.apply(params, obs)
    assert value.shape == (6,) and mean.shape == std.shape == (6, 2)
    plain = train.make_train(cfg.from_dict({"env": {"name": "swarm", "num_fish": 6, "num_neighbours": 3}}), load_data=False)
    assert plain.network.neighbour_features == 0  # SPEC 3's network by default
