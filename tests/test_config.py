"""Config validation: every bad key, type or value is one clear line."""

import pytest

from envs.schema import ConfigError
from imarl_jax import config as cfg


def test_defaults_and_overrides():
    c = cfg.from_dict({})
    assert c.vracer.gamma == 0.995 and c.env.params.num_fish == 25
    data = cfg.apply_overrides({"env": {"name": "swarm"}}, ["vracer.learning_rate=3e-4", "env.num_fish=10",
                                                            "train.tensorboard=true", "env.num_neighbours=5"])
    c = cfg.from_dict(data)
    assert c.vracer.learning_rate == pytest.approx(3e-4) and c.env.params.num_fish == 10 and c.train.tensorboard


@pytest.mark.parametrize("override, message", [
    ("vracer.gama=0.9", "vracer.gama: unknown key; allowed: "),
    ("vracer.gamma=1.5", "vracer.gamma: 1.5 is out of range"),
    ("train.num_envs=two", "train.num_envs: expected an integer, got 'two'"),
    ("train.num_envs=2.5", "train.num_envs: expected an integer"),
    ("train.tensorboard=1", "train.tensorboard: expected true or false"),
    ("vracer.distribution=beta", "vracer.distribution: 'beta' is not allowed; choose one of"),
    ("trian.seed=1", "trian: unknown key"),
    ("env.num_fish=1", "env.num_fish: 1 is out of range"),
    ("replay.start_size=10000000", "replay.start_size: 10000000 is out of range"),
    ("vracer=3", "vracer: expected a mapping"),
    ("networks.policy_encoder=deepsets", "networks.policy_encoder: 'deepsets' is not allowed; choose one of"),
    ("vracer.mean_penalty=-1", "vracer.mean_penalty: -1.0 is out of range; must be >= 0.0"),
])
def test_bad_values_name_the_key(override, message):
    with pytest.raises(ConfigError) as err:
        cfg.from_dict(cfg.apply_overrides({}, [override]))
    assert message in str(err.value)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("key", ["policy_encoder", "reward_encoder"])
def test_the_neighbour_encoder_needs_an_observation_of_neighbours(key):
    c = cfg.from_dict({"networks": {key: "neighbours"}})
    assert getattr(c.networks, key) == "neighbours"
    with pytest.raises(ConfigError, match=f"networks.{key}: neighbours needs an observation of neighbours "
                                          r"\(env swarm\), not env swimmer"):
        cfg.from_dict({"env": {"name": "swimmer"}, "networks": {key: "neighbours"}})


def test_the_mean_penalty_needs_a_mean_in_action_units():
    assert cfg.from_dict({"vracer": {"mean_penalty": 1.0}}).vracer.mean_penalty == 1.0
    with pytest.raises(ConfigError, match="vracer.mean_penalty: only for a mean in action units"):
        cfg.from_dict({"vracer": {"mean_penalty": 1.0, "distribution": "squashed_normal"}})


def test_files(tmp_path):
    with pytest.raises(ConfigError, match="nope.yaml: config file not found"):
        cfg.load_config(str(tmp_path / "nope.yaml"))
    bad = tmp_path / "bad.yaml"
    bad.write_text("train: {seed: [1,\n")
    with pytest.raises(ConfigError, match="bad.yaml: not valid YAML"):
        cfg.load_config(str(bad))
    with pytest.raises(ConfigError, match="expected section.key=value"):
        cfg.apply_overrides({}, ["vracer.gamma"])


def test_saved_config_round_trips(tmp_path):
    c = cfg.from_dict(cfg.apply_overrides({}, ["env.num_fish=12", "vracer.beta=0.2"]))
    path = str(tmp_path / "config.yaml")
    cfg.save_config(c, path)
    assert cfg.load_config(path) == c


def test_every_shipped_config_validates():
    import glob
    import os
    root = os.path.join(os.path.dirname(__file__), "..", "configs")
    paths = sorted(glob.glob(os.path.join(root, "*.yaml")))
    assert len(paths) >= 10
    from imarl_jax import sweep
    for path in paths:
        data = cfg.read_yaml(path)
        grid = sweep.grid_from_config(data.pop("sweep", None))
        groups = sweep.plan(data, grid)  # validates every grid point (one point without a sweep)
        assert groups and all(g.config.train.total_steps >= 1 for g in groups), path
