"""Stable-Baselines3 glue: PPO construction, the progress callback, and the episode loop.

Shared by the demonstrators (:mod:`genil.pipeline.demos`), the policy stage
(:mod:`genil.pipeline.rl`), the reward probes and D-REX's rollouts. Every PPO is built
by :func:`make_ppo` (on the selected device, :mod:`genil.infra.devices`), every PPO progress line goes through
:class:`genil.infra.progress.Progress`, and every rollout (demonstrator checkpoints,
probes, D-REX, evaluation) steps a single-env VecEnv through
:func:`episode_steps`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

import numpy as np

from genil.core.data import Trajectory
from genil.core.tasks import Task
from genil.infra.devices import selected_device
from genil.infra.progress import Log, Progress

if TYPE_CHECKING:  # methods (D-REX) record episodes here, and the config imports method modules by name
    from genil.configuration.config import PPOConfig

Act = Callable[[np.ndarray], np.ndarray]
"""A policy for a VecEnv: obs (n_envs, *obs_shape) -> actions (n_envs, *action_shape)."""


def ppo_class(ppo: PPOConfig):
    """The PPO class of ``ppo.backend``: SB3's ``PPO`` or :class:`genil.pipeline.ppo_numpy.NumpyPPO` (a subclass)."""
    if ppo.backend == "numpy":
        from genil.pipeline.ppo_numpy import NumpyPPO

        return NumpyPPO
    from stable_baselines3 import PPO

    return PPO


def ppo_device(ppo: PPOConfig) -> str:
    """Where a PPO of ``ppo`` computes: the selected device, but always the CPU for the numpy backend."""
    return "cpu" if ppo.backend == "numpy" else selected_device()


def make_ppo(task: Task, venv, ppo: PPOConfig, seed: int):
    """A PPO of ``ppo.backend`` on ``venv`` with the task's policy kind, on :func:`ppo_device`."""
    return ppo_class(ppo)(
        "CnnPolicy" if task.domain == "atari" else "MlpPolicy",
        venv,
        n_steps=ppo.n_steps,
        batch_size=ppo.batch_size,
        n_epochs=ppo.n_epochs,
        learning_rate=ppo.learning_rate,
        gamma=ppo.gamma,
        gae_lambda=ppo.gae_lambda,
        clip_range=ppo.clip_range,
        ent_coef=ppo.ent_coef,
        policy_kwargs=None if task.domain == "atari" else {"log_std_init": ppo.log_std_init},
        seed=seed,
        device=ppo_device(ppo),
        verbose=0,
    )


def progress_callback(what: str, total_updates: int, log: Log, steps_per_update: int | None = None):
    """An SB3 callback that logs progress (a :class:`~genil.infra.progress.Progress` line) after each PPO update."""
    from stable_baselines3.common.callbacks import BaseCallback

    class UpdateCallback(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.rollouts = 0
            self.progress = Progress(what, total_updates, log, unit="updates", steps_per_unit=steps_per_update)

        def _on_rollout_start(self) -> None:
            # Rollout k+1 starts right after update k.
            if self.rollouts:
                self.progress.update(self.rollouts)
            self.rollouts += 1

        def _on_step(self) -> bool:
            return True

        def _on_training_end(self) -> None:
            self.progress.update(self.rollouts, force=True)

    return UpdateCallback()


def episode_steps(venv, act: Act, n_episodes: int) -> Iterator[tuple[np.ndarray, np.ndarray, float, bool, dict]]:
    """Roll ``act`` in a single-env VecEnv until ``n_episodes`` episodes end.

    Yields, per step, ``(obs, action, reward, done, info)`` for the one env:
    the observation acted on (before the step), the action, the true reward,
    whether the episode ended, and the step's info dict.
    """
    if venv.num_envs != 1:
        raise ValueError(f"episodes are rolled in a VecEnv with one env, got {venv.num_envs}; use task.make_vec_env(1, seed)")
    finished = 0
    obs = venv.reset()
    while finished < n_episodes:
        action = act(obs)
        next_obs, reward, done, info = venv.step(action)
        ended = bool(done[0])
        yield obs[0], np.asarray(action)[0], float(reward[0]), ended, info[0]
        finished += ended
        obs = next_obs


def record_episodes(
    venv,
    act: Act,
    n_episodes: int,
    *,
    checkpoint: int = -1,
    seed: int = 0,
    label: str = "",
) -> list[Trajectory]:
    """Roll ``act`` in a single-env VecEnv for ``n_episodes`` full episodes.

    Step t records the observation the agent acted on, its action and the
    true reward it got. MuJoCo observations are stored as float32.
    """
    trajectories: list[Trajectory] = []
    observations, actions, rewards = [], [], []
    for obs, action, reward, done, info in episode_steps(venv, act, n_episodes):
        observations.append(obs)
        actions.append(action)
        rewards.append(reward)
        if done:
            stacked = np.stack(observations)
            if np.issubdtype(stacked.dtype, np.floating):
                stacked = stacked.astype(np.float32)
            trajectories.append(
                Trajectory(
                    observations=stacked,
                    actions=np.stack(actions),
                    rewards=np.asarray(rewards, dtype=np.float64),
                    checkpoint=checkpoint,
                    episode=len(trajectories),
                    seed=seed,
                    terminated=not info.get("TimeLimit.truncated", False),
                    label=label,
                )
            )
            observations, actions, rewards = [], [], []
    return trajectories
