from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest

from genil.cli import main
from genil.configuration import presets
from genil.configuration.presets import MUJOCO_TUNING
from genil.core.tasks import ATARI_FRAME_SKIP, PAPER_TASKS, TASKS, get_task
from genil.infra.errors import GenilError


def test_registry_has_the_papers_five_tasks_and_walker2d():
    assert set(PAPER_TASKS) == {"halfcheetah", "hopper", "breakout", "beamrider", "spaceinvaders"}
    assert set(TASKS) == set(PAPER_TASKS) | {"walker2d"}
    assert {t.env_id for t in TASKS.values()} == {
        "HalfCheetah-v5", "Hopper-v5", "Walker2d-v5", "ALE/Breakout-v5", "ALE/BeamRider-v5", "ALE/SpaceInvaders-v5",
    }


def test_every_mujoco_task_has_its_tuning_entry_and_presets_branch_on_no_task_name():
    """A MuJoCo task is one Task line plus one MUJOCO_TUNING entry: nothing in the presets names a task."""
    assert {name for name, task in TASKS.items() if task.domain == "mujoco"} == set(MUJOCO_TUNING)
    source = (Path(presets.__file__)).read_text()
    assert "task.name ==" not in source and "task.name !=" not in source and "task.name in" not in source


def test_a_mujoco_task_without_a_tuning_entry_is_one_clear_error(monkeypatch):
    monkeypatch.delitem(MUJOCO_TUNING, "walker2d")
    with pytest.raises(GenilError, match="MuJoCo task 'walker2d' has no entry in MUJOCO_TUNING"):
        presets.core_preset_values("smoke", "walker2d")


def test_walker2d_added_as_data_runs_end_to_end(tmp_path):
    """The real path (a PPO demonstrator, the demo cache, a reward method, the extrapolation stage, tidy rows) on
    the task added as data, at a few updates (``make smoke TASK=walker2d`` runs the same path at smoke size)."""
    shrink = ["demos.updates=8", "demos.ppo.n_steps=256", "demos.checkpoint_every=2", "demos.bad_checkpoint=2", "demos.good_checkpoint=4",
              "demos.unseen_checkpoints=0,6,8", "demos.misordered=warn", "snippets.min_length=5",
              "snippets.max_length=10", "snippets.n_pairs=50"]
    argv = ["run", "--task", "walker2d", "--method", "trex", "--preset", "smoke", "--stage", "extrapolation",
            "--results-dir", str(tmp_path / "results"), "--cache-dir", str(tmp_path / "cache"), "--quiet"]
    assert main([*argv, *[item for override in shrink for item in ("--set", override)]]) == 0
    runs = pd.read_parquet(tmp_path / "results" / "smoke" / "runs.parquet")
    assert set(runs["task"]) == {"walker2d"} and set(runs["method"]) == {"trex"}
    assert np.isfinite(runs.loc[runs["metric"] == "spearman", "value"]).all()


@pytest.mark.parametrize("name", sorted(TASKS))
def test_each_task_builds_and_steps(name):
    task = get_task(name)
    venv = task.make_vec_env(2, seed=0, max_episode_steps=20)
    obs = venv.reset()
    assert obs.shape == (2, *task.observation_shape)
    for _ in range(25):  # past the time limit: episodes end and reset
        obs, reward, done, info = venv.step(np.array([venv.action_space.sample() for _ in range(2)]))
    assert obs.shape == (2, *task.observation_shape)
    assert reward.shape == (2,)
    venv.close()
    assert task.reward_net == ("cnn" if task.domain == "atari" else "mlp")


def test_atari_frame_skip_is_four_not_sixteen():
    """ALE v5 skips 4 frames itself; with frameskip=1 only SB3's AtariWrapper skips (4)."""
    env = get_task("breakout").make_env()
    ale = env.unwrapped.ale
    env.reset(seed=0)
    before = ale.getEpisodeFrameNumber()
    env.step(0)
    assert ale.getEpisodeFrameNumber() - before == ATARI_FRAME_SKIP
    spec = env.unwrapped.spec
    assert spec.kwargs["frameskip"] == 1
    assert spec.kwargs["repeat_action_probability"] == pytest.approx(0.25)
    assert ale.getFloat("repeat_action_probability") == pytest.approx(0.25)
    env.close()


def test_atari_training_mode_clips_rewards_and_eval_mode_does_not():
    from stable_baselines3.common.atari_wrappers import ClipRewardEnv, EpisodicLifeEnv

    def wrappers(env):
        found = []
        while isinstance(env, gym.Wrapper):
            found.append(type(env))
            env = env.env
        return found

    task = get_task("spaceinvaders")
    assert {ClipRewardEnv, EpisodicLifeEnv} <= set(wrappers(task.make_env(training=True)))
    assert not {ClipRewardEnv, EpisodicLifeEnv} & set(wrappers(task.make_env(training=False)))


@pytest.mark.parametrize("name,top,bottom", [("breakout", 7, 0), ("spaceinvaders", 8, 0), ("beamrider", 16, 12)])
def test_score_masks_cover_the_score_rows(name, top, bottom, tmp_path):
    task = get_task(name)
    mask = task.frame_mask()
    assert mask.shape == (84, 84)
    assert (mask[:top] == 0).all() and (mask[top:84 - bottom] == 1).all()
    assert (mask[84 - bottom:] == 0).all() and mask.sum() == (84 - top - bottom) * 84
    env = task.make_env()
    frame, _ = env.reset(seed=0)
    for _ in range(30):
        frame, *_ = env.step(env.action_space.sample())
    frame = frame[:, :, 0]
    # The score is drawn in the masked rows: they are not blank before masking, and blank after.
    assert frame[:top].max() > 0
    masked = (frame * mask).astype(np.uint8)
    assert masked[:top].max() == 0
    import cv2

    image = np.concatenate([frame, masked], axis=1)
    path = tmp_path / f"{name}_mask.png"
    cv2.imwrite(str(path), cv2.resize(image, (image.shape[1] * 4, image.shape[0] * 4), interpolation=cv2.INTER_NEAREST))
    assert cv2.imread(str(path)).shape[:2] == (336, 672)


def test_mujoco_tasks_have_no_mask():
    assert get_task("hopper").frame_mask() is None


def test_unknown_task_lists_the_known_ones():
    with pytest.raises(GenilError, match="unknown task 'cheetah'.*halfcheetah"):
        get_task("cheetah")
