import numpy as np
import pytest

from genil.core.data import DemoSet, Trajectory
from genil.infra.errors import DataError


def trajectory(length=20, obs_shape=(17,), checkpoint=0, rng=None, dtype=np.float32):
    rng = rng or np.random.default_rng(0)
    obs = rng.normal(size=(length, *obs_shape)).astype(dtype)
    return Trajectory(obs, rng.normal(size=(length, 6)).astype(np.float32), rng.normal(size=length), checkpoint=checkpoint)


def demo_set(obs_shape=(17,), dtype=np.float32):
    rng = np.random.default_rng(1)
    trajectories = tuple(trajectory(20 + k, obs_shape, k, rng, dtype) for k in range(5))
    return DemoSet("halfcheetah", trajectories, bad=0, good=1, unseen=(2, 3, 4), metadata={"note": "test"})


@pytest.mark.parametrize("obs_shape,dtype", [((17,), np.float32), ((84, 84, 4), np.uint8)])
def test_save_load_round_trip(tmp_path, obs_shape, dtype):
    original = demo_set(obs_shape, dtype)
    path = original.save(tmp_path / "demos.npz")
    loaded = DemoSet.load(path)
    assert (loaded.task, loaded.bad, loaded.good, loaded.unseen) == ("halfcheetah", 0, 1, (2, 3, 4))
    assert loaded.metadata == {"note": "test"}
    for a, b in zip(original.trajectories, loaded.trajectories, strict=False):
        np.testing.assert_array_equal(a.observations, b.observations)
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.rewards, b.rewards)
        assert a.checkpoint == b.checkpoint and a.observations.dtype == b.observations.dtype
    assert not list(tmp_path.glob("*.tmp*")), "no temporary file is left behind"


def test_state_only_view_hides_actions_rewards_and_unseen():
    view = demo_set().observations_only()
    assert set(vars(view)) == {"task", "bad", "good", "bad_terminated", "good_terminated"}
    source = demo_set()
    assert (view.bad_terminated, view.good_terminated) == (source.trajectories[source.bad].terminated,
                                                           source.trajectories[source.good].terminated)
    for name in ("actions", "rewards", "episode_return", "unseen", "trajectories"):
        assert not hasattr(view, name)
    with pytest.raises(ValueError):
        view.good[0, 0] = 1.0  # read-only: a method cannot write into the stored demos


def test_training_view_has_only_the_two_demos():
    source = demo_set()
    view = source.training_view()
    assert view.bad is source.trajectories[0] and view.good is source.trajectories[1]
    assert not hasattr(view, "unseen")


def test_truncated_file_is_a_clear_error(tmp_path):
    path = demo_set().save(tmp_path / "demos.npz")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match="truncated or corrupt.*regenerate"):
        DemoSet.load(path)


def test_wrong_version_and_foreign_file(tmp_path):
    import json

    source = demo_set()
    path = source.save(tmp_path / "demos.npz")
    with np.load(path) as archive:
        arrays = dict(archive)
    header = json.loads(arrays["header"].tobytes())
    header["version"] = 99
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    np.savez(tmp_path / "v99.npz", **arrays)
    with pytest.raises(DataError, match="version 99"):
        DemoSet.load(tmp_path / "v99.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(DataError, match="truncated or corrupt|not a genil demo file"):
        DemoSet.load(tmp_path / "other.npz")
    with pytest.raises(DataError, match="does not exist"):
        DemoSet.load(tmp_path / "missing.npz")


def test_nan_observation_names_the_step():
    obs = np.zeros((10, 17), dtype=np.float32)
    obs[7, 3] = np.nan
    with pytest.raises(DataError, match="NaN or infinite observation at step 7"):
        Trajectory(obs, np.zeros((10, 6)), np.zeros(10), checkpoint=3)


def test_empty_and_ragged_trajectories():
    with pytest.raises(DataError, match="empty"):
        Trajectory(np.zeros((0, 17)), np.zeros((0, 6)), np.zeros(0))
    with pytest.raises(DataError, match="one entry per step"):
        Trajectory(np.zeros((5, 17)), np.zeros((4, 6)), np.zeros(5))


def test_mixed_observation_shapes_and_task_mismatch():
    with pytest.raises(DataError, match="mixes observation shapes"):
        DemoSet("hopper", (trajectory(obs_shape=(11,)), trajectory(obs_shape=(17,)), trajectory(), trajectory()), 0, 1, (2, 3))
    source = demo_set()
    with pytest.raises(DataError, match="holds demos of task 'halfcheetah', not 'hopper'"):
        source.check_task("hopper", (11,), "demos.npz")
    with pytest.raises(DataError, match=r"shape \(17,\).*produces \(11,\)"):
        source.check_task("halfcheetah", (11,), "demos.npz")


def test_roles_must_be_distinct_and_in_range():
    trajectories = tuple(trajectory() for _ in range(4))
    with pytest.raises(DataError, match="distinct"):
        DemoSet("halfcheetah", trajectories, 0, 0, (2, 3))
    with pytest.raises(DataError, match="outside"):
        DemoSet("halfcheetah", trajectories, 0, 1, (2, 9))
