"""The five benchmark tasks: environment ids, wrappers, score masks, network kind.

MuJoCo tasks use the v5 state vector as the observation. Atari tasks use the
ALE v5 ids built with ``frameskip=1`` so that SB3's :class:`AtariWrapper` does
the only frame skip (4, max-pooled over the last two frames); without it the
v5 env's own skip of 4 compounds to a 16-frame skip. Sticky actions stay at the
v5 default ``repeat_action_probability=0.25`` (Machado et al., 2018) and are
recorded in every config. Observations are 84x84 grey frames, 4 stacked,
channel-last ``(84, 84, 4)`` uint8.

Two env modes:

* ``training=True`` (demonstrator PPO on the true reward): Atari rewards are
  clipped to their sign and a lost life ends the episode, as is standard.
* ``training=False`` (demo rollouts, evaluation, PPO on a learned reward):
  full episodes, unclipped true reward.
"""

from __future__ import annotations

import functools
import sys
from dataclasses import dataclass
from typing import Literal

import gymnasium as gym
import numpy as np

from genil.infra.errors import GenilError, unknown_name

ATARI_FRAME_SKIP = 4
ATARI_FRAME_STACK = 4
ATARI_SCREEN = 84


MUJOCO_DEPRECATION = "'settotalmass' is deprecated"
"""Gymnasium's v5 model files use a compiler attribute MuJoCo 3.3+ deprecates; its warning, four lines on stderr
at every env built, would come before (and split) any one-line error."""


def _mujoco_warning(message: str) -> None:
    if MUJOCO_DEPRECATION not in message:
        print(f"WARNING: {message}", file=sys.stderr, flush=True)  # as MuJoCo's own handler prints it


def _make_mujoco(env_id: str, **kwargs) -> gym.Env:
    """``gym.make(env_id)`` with MuJoCo's warnings routed through :func:`_mujoco_warning` (the deprecation dropped)."""
    import mujoco

    mujoco.set_mju_user_warning(_mujoco_warning)
    return gym.make(env_id, **kwargs)


@functools.cache
def _terminates_when_unhealthy(env_id: str) -> bool:
    env = _make_mujoco(env_id)
    try:
        return bool(getattr(env.unwrapped, "_terminate_when_unhealthy", False))
    finally:
        env.close()


@dataclass(frozen=True)
class Task:
    """One benchmark task.

    ``mask_top_rows`` / ``mask_bottom_rows`` are rows of the 84x84 frame that
    hold the score and lives; the reward net sees them as zeros so it cannot
    learn to read the score (causal confusion).
    """

    name: str
    env_id: str
    domain: Literal["mujoco", "atari"]
    mask_top_rows: int = 0
    mask_bottom_rows: int = 0
    sticky_action_probability: float = 0.25

    @property
    def terminates_when_unhealthy(self) -> bool:
        """A MuJoCo task whose episode ends when the body falls (gymnasium's ``terminate_when_unhealthy``, read
        from the env), so an episode's length says how long it stayed up."""
        return self.domain == "mujoco" and _terminates_when_unhealthy(self.env_id)

    @property
    def reward_net(self) -> Literal["mlp", "cnn"]:
        return "cnn" if self.domain == "atari" else "mlp"

    @property
    def observation_shape(self) -> tuple[int, ...]:
        if self.domain == "atari":
            return (ATARI_SCREEN, ATARI_SCREEN, ATARI_FRAME_STACK)
        env = _make_mujoco(self.env_id)
        shape = env.observation_space.shape
        env.close()
        return tuple(shape)

    def frame_mask(self) -> np.ndarray | None:
        """(84, 84) float32 with 0 on masked rows and 1 elsewhere; None for MuJoCo."""
        if self.domain != "atari":
            return None
        mask = np.ones((ATARI_SCREEN, ATARI_SCREEN), dtype=np.float32)
        mask[: self.mask_top_rows] = 0.0
        if self.mask_bottom_rows:
            mask[ATARI_SCREEN - self.mask_bottom_rows :] = 0.0
        return mask

    def policy_needs_gpu(self, preset: str) -> bool:
        """Whether this task's policy stage needs a GPU at ``preset``: Atari's CNN PPO above ``smoke`` (at ~120 env
        steps per second on one core, one small-preset policy is hours and a paper one days)."""
        return self.domain == "atari" and preset != "smoke"

    def make_env(self, *, training: bool = False, max_episode_steps: int | None = None, terminate: bool = True) -> gym.Env:
        """One unstacked env (Atari frames are (84, 84, 1)); stacking is done by the VecEnv.

        ``terminate=False``: a task that :attr:`terminates_when_unhealthy` goes on after a fall (the reward probes'
        ``fallen``); on other tasks it changes nothing.
        """
        if self.domain == "mujoco":
            keep_going = {} if terminate or not self.terminates_when_unhealthy else {"terminate_when_unhealthy": False}
            env = _make_mujoco(self.env_id, max_episode_steps=max_episode_steps, **keep_going)
        else:
            import ale_py
            from stable_baselines3.common.atari_wrappers import AtariWrapper

            gym.register_envs(ale_py)
            env = gym.make(
                self.env_id,
                frameskip=1,
                repeat_action_probability=self.sticky_action_probability,
            )
            env = AtariWrapper(
                env,
                frame_skip=ATARI_FRAME_SKIP,
                screen_size=ATARI_SCREEN,
                terminal_on_life_loss=training,
                clip_reward=training,
            )
            if max_episode_steps is not None:
                env = gym.wrappers.TimeLimit(env, max_episode_steps=max_episode_steps)
        return env

    def make_vec_env(
        self,
        n_envs: int,
        seed: int,
        *,
        training: bool = False,
        max_episode_steps: int | None = None,
        terminate: bool = True,
    ):
        """A seeded ``DummyVecEnv`` with a ``Monitor`` per env (true episode returns in infos); ``terminate``: as
        in :meth:`make_env`.

        Atari envs are frame-stacked to (84, 84, 4). ``DummyVecEnv`` is used
        throughout: on 2 cores it beats ``SubprocVecEnv`` for MuJoCo.
        """
        from stable_baselines3.common.monitor import Monitor
        from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack

        def factory(index: int):
            def make() -> gym.Env:
                env = Monitor(self.make_env(training=training, max_episode_steps=max_episode_steps, terminate=terminate))
                env.action_space.seed(seed + index)
                return env

            return make

        venv = DummyVecEnv([factory(i) for i in range(n_envs)])
        venv.seed(seed)
        if self.domain == "atari":
            venv = VecFrameStack(venv, n_stack=ATARI_FRAME_STACK, channels_order="last")
        return venv


TASKS: dict[str, Task] = {
    task.name: task
    for task in (
        Task("halfcheetah", "HalfCheetah-v5", "mujoco"),
        Task("hopper", "Hopper-v5", "mujoco"),
        Task("walker2d", "Walker2d-v5", "mujoco"),
        Task("breakout", "ALE/Breakout-v5", "atari", mask_top_rows=7),
        Task("beamrider", "ALE/BeamRider-v5", "atari", mask_top_rows=16, mask_bottom_rows=12),
        Task("spaceinvaders", "ALE/SpaceInvaders-v5", "atari", mask_top_rows=8),
    )
}


PAPER_TASKS: tuple[str, ...] = ("halfcheetah", "hopper", "breakout", "beamrider", "spaceinvaders")
"""The paper's five tasks (Table 1); :data:`TASKS` may hold more (walker2d: a MuJoCo task added as data)."""


def get_task(name: str) -> Task:
    """Look a task up by name; unknown names get the list of known ones."""
    try:
        return TASKS[name]
    except KeyError:
        raise GenilError(unknown_name("task", name, list(TASKS))) from None
