import numpy as np

from genil.configuration.config import preset
from genil.core.data import DemoSet
from genil.core.tasks import get_task
from genil.infra.provenance import hardware
from genil.pipeline.demos import demos_dir, load_or_create_demos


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
    assert demo_set.metadata["hardware"] == hardware("cpu"), "a demo set names the CPU, torch and device it was made on"


def test_demos_are_cached_by_content(halfcheetah_demos, cache_dir):
    config = preset("smoke", "halfcheetah")
    messages = []
    demo_set, path = load_or_create_demos(config, cache_dir, messages.append)
    assert any("cached" in m for m in messages) and not any("training PPO" in m for m in messages)
    assert path.parent == demos_dir(cache_dir, get_task("halfcheetah"), config.demos, 0)
    assert DemoSet.load(path).trajectories[0].episode_return == halfcheetah_demos.trajectories[0].episode_return


def test_a_corrupt_cached_demo_file_is_moved_aside_and_rerecorded(halfcheetah_demos, cache_dir, cache_copy):
    config = preset("smoke", "halfcheetah")
    private = cache_copy(demos_dir(cache_dir, get_task("halfcheetah"), config.demos, 0))  # the shared entry stays whole
    path = demos_dir(private, get_task("halfcheetah"), config.demos, 0) / "demos.npz"
    original = path.read_bytes()
    path.write_bytes(original[:1000])
    messages = []
    demo_set, _ = load_or_create_demos(config, private, messages.append)
    assert any("moved it to" in m for m in messages)
    assert list(path.parent.glob("demos.corrupt-*.npz")), "the corrupt file is kept for inspection, not deleted"
    # Checkpoints were cached, so only the rollouts were redone, and they reproduce the same demos.
    assert not any("training PPO" in m for m in messages)
    np.testing.assert_array_equal(demo_set.trajectories[1].observations, halfcheetah_demos.trajectories[1].observations)
