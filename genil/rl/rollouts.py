"""The episode loop: every rollout (demonstrator checkpoints, reward probes, D-REX, evaluation) steps a
single-env VecEnv through :func:`episode_steps`."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np

from genil.core.data import Trajectory

Act = Callable[[np.ndarray], np.ndarray]
"""A policy for a VecEnv: obs (n_envs, *obs_shape) -> actions (n_envs, *action_shape)."""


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
