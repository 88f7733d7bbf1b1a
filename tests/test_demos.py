import numpy as np

from genil.core.data import DemoSet
from genil.core.tasks import get_task
from genil.demos.training import demos_dir, load_or_create_demos
from genil.infra.provenance import hardware
from genil.methods.registry import preset, resolve_config

TINY = ("demos.updates=8", "demos.checkpoint_every=2", "demos.bad_checkpoint=2", "demos.good_checkpoint=4",
        "demos.unseen_checkpoints=0,6,8", "demos.misordered=warn", "demos.ppo.n_steps=256", "demos.max_episode_steps=200")
"""A demonstrator of a few seconds: PPO trained and its checkpoints rolled out by the real path."""


def test_smoke_halfcheetah_demos_have_a_real_spread_of_quality(halfcheetah_demos):
    demo_set = halfcheetah_demos
    bad = demo_set.trajectories[demo_set.bad]
    good = demo_set.trajectories[demo_set.good]
    unseen = np.array([t.episode_return for t in demo_set.unseen_trajectories])
    config = preset("smoke", "halfcheetah").demos
    assert (bad.checkpoint, good.checkpoint) == (config.bad_checkpoint, config.good_checkpoint)
    assert sorted({t.checkpoint for t in demo_set.unseen_trajectories}) == sorted(config.unseen_checkpoints)
    assert good.episode_return > bad.episode_return
    assert unseen.min() < bad.episode_return and unseen.max() > good.episode_return
    # Later checkpoints are better on the whole: the demonstrator really learned.
    checkpoints = np.array([t.checkpoint for t in demo_set.unseen_trajectories])
    assert np.corrcoef(checkpoints, unseen)[0, 1] > 0.5
    assert bad.actions.shape == (len(bad), 6) and bad.observations.dtype == np.float32


def test_demos_are_cached_by_content(halfcheetah_demos, cache_dir):
    config = preset("smoke", "halfcheetah")
    messages = []
    demo_set, path = load_or_create_demos(config, cache_dir, messages.append)
    assert any("cached" in m for m in messages) and not any("training PPO" in m for m in messages)
    assert path.parent == demos_dir(cache_dir, get_task("halfcheetah"), config.demos, 0)
    assert DemoSet.load(path).trajectories[0].episode_return == halfcheetah_demos.trajectories[0].episode_return


def test_a_corrupt_cached_demo_file_is_moved_aside_and_rerecorded(tmp_path):
    config = resolve_config("smoke", "halfcheetah", TINY)
    demo_set, path = load_or_create_demos(config, tmp_path, lambda _: None)
    assert demo_set.metadata["hardware"] == hardware("cpu"), "a demo set names the CPU, torch and device it was made on"
    path.write_bytes(path.read_bytes()[:1000])
    messages = []
    again, _ = load_or_create_demos(config, tmp_path, messages.append)
    assert any("moved it to" in m for m in messages)
    assert list(path.parent.glob("demos.corrupt-*.npz")), "the corrupt file is kept for inspection, not deleted"
    # Checkpoints were cached, so only the rollouts were redone, and they reproduce the same demos.
    assert not any("training PPO" in m for m in messages)
    for first, second in zip(demo_set.trajectories, again.trajectories, strict=True):
        np.testing.assert_array_equal(first.observations, second.observations)
