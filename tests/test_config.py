import dataclasses

import pytest

from genil.configuration.presets import PRESETS, defines
from genil.core.tasks import TASKS
from genil.infra.errors import ConfigError, GenilError
from genil.methods.registry import config_from_dict, preset, resolve_config


@pytest.mark.parametrize("name", PRESETS)
@pytest.mark.parametrize("task", sorted(TASKS))
def test_every_preset_resolves_for_every_task_and_round_trips(name, task):
    if not defines(name, task):
        with pytest.raises(ConfigError, match="has no small preset"):  # its pilot did not learn (Atari budget rule)
            preset(name, task)
        return
    config = preset(name, task)
    assert config.preset == name and config.task == task
    assert config_from_dict(config.to_dict()) == config
    demos = config.demos
    unseen = set(demos.unseen_checkpoints)
    assert min(unseen) < demos.bad_checkpoint and max(unseen) > demos.good_checkpoint, "unseen must bracket the demos"
    assert any(demos.bad_checkpoint < c < demos.good_checkpoint for c in unseen)


def test_paper_preset_records_the_papers_choices():
    mujoco = preset("paper", "hopper")
    assert (mujoco.demos.checkpoint_every, mujoco.demos.bad_checkpoint, mujoco.demos.good_checkpoint) == (20, 40, 220)
    assert mujoco.policy.updates == 480 and mujoco.policy.n_models == 5
    atari = preset("paper", "breakout")
    assert (atari.demos.checkpoint_every, atari.demos.bad_checkpoint, atari.demos.good_checkpoint) == (20, 400, 1000)
    assert atari.policy.updates == 3000
    for config in (mujoco, atari):
        assert config.genetic.n_offspring == 12
        assert (config.genetic.p_mutation, config.genetic.p_crossover) == (0.05, 0.9)
        assert config.genetic.crossover_step < 10
        assert (config.snippets.n_pairs, config.snippets.min_length, config.snippets.max_length) == (5000, 100, 300)


def test_configs_are_frozen():
    config = preset("smoke", "halfcheetah")
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.genetic.n_offspring = 3


def test_overrides_are_typed():
    config = resolve_config(
        "smoke", "halfcheetah",
        ["genetic.crossover_step=5", "genetic.p_mutation=0.1", "snippets.progress_constraint=true",
         "drex.noise_levels=1.0,0.5", "demos.ppo.n_epochs=3", "policy.max_episode_steps=none"],
    )
    assert config.genetic.crossover_step == 5
    assert config.genetic.p_mutation == 0.1
    assert config.snippets.progress_constraint is True
    assert config.drex.noise_levels == (1.0, 0.5)
    assert config.demos.ppo.n_epochs == 3
    assert config.policy.max_episode_steps is None


@pytest.mark.parametrize(
    "override,message",
    [
        ("genetic.crossover_stp=5", "has no field 'crossover_stp'; did you mean 'crossover_step'?"),
        ("genetc.crossover_step=5", "has no section 'genetc'; did you mean 'genetic'?"),
        ("genetic.crossover_step=five", "expected a value of type int"),
        ("genetic.crossover_step=0", "genetic.crossover_step"),
        ("genetic.n_offspring=0", "genetic.n_offspring"),
        ("genetic.p_mutation=1.5", "genetic.p_mutation"),
        ("genetic.p_crossover=-0.1", "genetic.p_crossover"),
        ("snippets.min_length=0", "snippets.min_length"),
        ("demos.bad_checkpoint=40", "demos.bad_checkpoint"),
        ("demos.unseen_checkpoints=0,3", "demos.unseen_checkpoints"),
        ("policy.control_cost_weight=-1", "policy.control_cost_weight"),
        ("drex.noise_levels=2.0,0.5", "drex.noise_levels"),
        ("reward.learning_rate=0", "reward.learning_rate"),
        ("nonsense", "must look like section.field=value"),
    ],
)
def test_bad_overrides_name_the_field(override, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        resolve_config("smoke", "halfcheetah", [override])


def test_unknown_preset_and_task():
    with pytest.raises(ConfigError, match="unknown preset 'tiny'.*smoke, small, paper"):
        preset("tiny", "hopper")
    with pytest.raises(GenilError, match="unknown task"):
        preset("smoke", "walker")


def test_stored_config_must_be_complete_and_known():
    data = preset("smoke", "hopper").to_dict()
    data["genetic"]["extra"] = 1
    with pytest.raises(ConfigError, match="unknown field"):
        config_from_dict(data)
    data = preset("smoke", "hopper").to_dict()
    del data["reward"]
    with pytest.raises(ConfigError, match="missing field 'reward'"):
        config_from_dict(data)


def test_a_config_survives_pickling_for_worker_processes():
    import pickle

    config = resolve_config("small", "hopper", ["drex.rollouts_per_level=4", "genetic.crossover_step=3"])
    again = pickle.loads(pickle.dumps(config))
    assert again == config and again.drex.rollouts_per_level == 4 and again.genetic.crossover_step == 3
