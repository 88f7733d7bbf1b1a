"""Policy learning on a learned reward, and evaluation on the true return.

PPO sees the learned reward, computed on the state each env arrived in (for a
finished episode: its terminal observation, not the reset observation the
VecEnv returns). :class:`LearnedRewardVecEnv` records those states while PPO
collects a rollout and hands PPO a zero placeholder reward; at the rollout's
end :class:`RelabelRollout` computes the learned reward for every env and
step of the rollout in ONE batched forward pass, adds it to the rollout
buffer and recomputes returns and advantages. Adding (rather than
overwriting) keeps SB3's bootstrap ``gamma * V(terminal state)`` on
time-limit truncations, which SB3 adds to the step's reward. One call per
rollout instead of one per env step is what keeps PPO on the learned reward
about as fast as on the true reward (``benchmarks/test_bench_rl.py``).

The learned reward is optionally scaled by a running estimate of the std of
its discounted return, updated step by step in time order (as SB3's
``VecNormalize`` does for rewards; no mean is subtracted, so its sign
survives), and on MuJoCo an optional control cost ``-w * ||a||^2`` is added
(the T-REX reference code adds it; off by default, recorded in every config).
The true reward is kept in ``info["true_reward"]`` and the ``Monitor`` below
the wrapper still records true episode returns.

Evaluation always uses a fresh env with its own seed and reports the sum of
the true per-step rewards per episode (never, e.g., the final x-position).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from genil.config import PolicyConfig
from genil.demos import Act, episode_steps, make_ppo, progress_callback
from genil.progress import Log
from genil.tasks import Task

RewardFn = Callable[[np.ndarray], np.ndarray]


class LearnedRewardVecEnv(VecEnvWrapper):
    """A VecEnv that records arrival states and actions and returns reward 0; see :meth:`pop_rewards`.

    ``reward_fn``: (n, *obs_shape) -> (n,), the learned reward of n states.
    """

    def __init__(
        self,
        venv: VecEnv,
        reward_fn: RewardFn,
        *,
        control_cost_weight: float = 0.0,
        normalize: bool = True,
        gamma: float = 0.99,
        epsilon: float = 1e-8,
    ):
        super().__init__(venv)
        self.reward_fn = reward_fn
        self.control_cost_weight = control_cost_weight
        self.normalize = normalize
        self.gamma = gamma
        self.epsilon = epsilon
        # Running count, sum and sum of squares (float64) of every env's discounted learned return so far,
        # taken about a fixed shift (the first step's mean return) so the variance does not cancel.
        self.return_count, self.return_sum, self.return_sumsq = 0, 0.0, 0.0
        self.return_shift: float | None = None
        self.discounted_return = np.zeros(venv.num_envs)
        self._actions: np.ndarray | None = None
        self._arrived: list[np.ndarray] = []
        self._step_actions: list[np.ndarray] = []
        self._dones: list[np.ndarray] = []

    def reset(self) -> np.ndarray:
        self.discounted_return[:] = 0.0
        self._clear_record()
        return self.venv.reset()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions
        self.venv.step_async(actions)

    def step_wait(self):
        obs, true_reward, dones, infos = self.venv.step_wait()
        arrived = obs.copy()
        for i in np.flatnonzero(dones):
            arrived[i] = infos[i]["terminal_observation"]
        self._arrived.append(arrived)
        self._dones.append(np.array(dones, dtype=bool))
        if self.control_cost_weight:
            self._step_actions.append(np.asarray(self._actions, dtype=np.float64).reshape(self.num_envs, -1))
        for info, value in zip(infos, true_reward, strict=False):
            info["true_reward"] = float(value)
        return obs, np.zeros(self.num_envs, dtype=np.float32), dones, infos

    @property
    def recorded_steps(self) -> int:
        return len(self._arrived)

    def pop_rewards(self) -> np.ndarray:
        """The learned (normalised) rewards of the steps since the last call: (n_steps, n_envs), float32.

        One ``reward_fn`` call over all n_steps * n_envs recorded states; the
        record is then cleared.
        """
        n_steps = len(self._arrived)
        if not n_steps:
            return np.zeros((0, self.num_envs), dtype=np.float32)
        states = np.concatenate(self._arrived)  # (n_steps * n_envs, *obs_shape), step-major
        reward = np.asarray(self.reward_fn(states), dtype=np.float64).reshape(n_steps, self.num_envs)
        if self.control_cost_weight:
            reward = reward - self.control_cost_weight * np.square(np.stack(self._step_actions)).sum(axis=2)
        if self.normalize:
            reward = reward / self._running_return_std(reward, np.stack(self._dones))
        self._clear_record()
        return reward.astype(np.float32)

    def _clear_record(self) -> None:
        for record in (self._arrived, self._step_actions, self._dones):
            record.clear()

    def _running_return_std(self, reward: np.ndarray, dones: np.ndarray) -> np.ndarray:
        """Std of all discounted returns seen up to and including each step: (n_steps, 1)."""
        returns = np.empty_like(reward)
        running = self.discounted_return
        for t in range(len(reward)):
            running = running * self.gamma + reward[t]
            returns[t] = running
            running = np.where(dones[t], 0.0, running)
        self.discounted_return = running
        if self.return_shift is None:
            self.return_shift = float(returns[0].mean())
        returns -= self.return_shift
        counts = self.return_count + self.num_envs * np.arange(1, len(reward) + 1)
        sums = self.return_sum + np.cumsum(returns.sum(axis=1))
        sumsqs = self.return_sumsq + np.cumsum(np.square(returns).sum(axis=1))
        self.return_count, self.return_sum, self.return_sumsq = int(counts[-1]), float(sums[-1]), float(sumsqs[-1])
        variance = np.maximum(sumsqs / counts - np.square(sums / counts), 0.0)
        return np.sqrt(variance + self.epsilon)[:, None]


class RelabelRollout(BaseCallback):
    """Adds the learned rewards to PPO's rollout buffer at the end of each rollout and recomputes GAE."""

    def __init__(self, venv: LearnedRewardVecEnv):
        super().__init__()
        self.venv = venv

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        buffer = self.model.rollout_buffer
        if self.venv.recorded_steps != buffer.buffer_size:
            raise RuntimeError(f"recorded {self.venv.recorded_steps} env steps for a rollout of {buffer.buffer_size}")
        buffer.rewards += self.venv.pop_rewards()
        buffer.compute_returns_and_advantage(last_values=self.locals["values"], dones=self.locals["dones"])


def train_policy(
    task: Task,
    config: PolicyConfig,
    seed: int,
    log: Log,
    reward_fn: RewardFn | None = None,
):
    """PPO for ``config.updates`` updates on ``reward_fn`` (the true reward when None)."""
    venv = task.make_vec_env(config.n_envs, seed, max_episode_steps=config.max_episode_steps)
    callbacks = [progress_callback(f"PPO {task.name}", config.updates, log, steps_per_update=config.steps_per_update)]
    if reward_fn is not None:
        venv = LearnedRewardVecEnv(
            venv,
            reward_fn,
            control_cost_weight=config.control_cost_weight if task.domain == "mujoco" else 0.0,
            normalize=config.normalize_reward,
            gamma=config.ppo.gamma,
        )
        callbacks.insert(0, RelabelRollout(venv))
    model = make_ppo(task, venv, config.ppo, seed)
    model.learn(total_timesteps=config.timesteps, callback=CallbackList(callbacks))
    venv.close()
    return model


def ppo_act(model, deterministic: bool) -> Act:
    return lambda obs: model.predict(obs, deterministic=deterministic)[0]


@dataclass(frozen=True)
class Evaluation:
    """True returns and lengths of ``n`` evaluation episodes: (n,) each."""

    returns: np.ndarray
    lengths: np.ndarray


def evaluate(task: Task, act: Act, n_episodes: int, seed: int, max_episode_steps: int | None) -> Evaluation:
    """Run ``act`` for ``n_episodes`` full episodes on the true reward (fresh env, own seed)."""
    venv = task.make_vec_env(1, seed, max_episode_steps=max_episode_steps)
    returns, lengths = [], []
    episode_return, episode_length = 0.0, 0
    for _obs, _action, reward, done, _info in episode_steps(venv, act, n_episodes):
        episode_return += reward
        episode_length += 1
        if done:
            returns.append(episode_return)
            lengths.append(episode_length)
            episode_return, episode_length = 0.0, 0
    venv.close()
    return Evaluation(np.asarray(returns), np.asarray(lengths))
