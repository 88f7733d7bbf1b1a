"""Policy learning on a learned reward, and evaluation on the true return.

:class:`LearnedRewardVecEnv` replaces the environment's reward with the
learned one, computed for all envs in one batched forward pass on the state
each env arrived in (for a finished episode: its terminal observation, not the
reset observation the VecEnv returns). The true reward is kept in
``info["true_reward"]`` and the ``Monitor`` below it still records true
episode returns. The learned reward is optionally scaled by a running
estimate of the std of its discounted return (as SB3's ``VecNormalize`` does
for rewards; no mean is subtracted, so its sign survives), and on MuJoCo an
optional control cost ``-w * ||a||^2`` is added (the T-REX reference code adds
it; off by default, recorded in every config).

Evaluation always uses a fresh env with its own seed and reports the sum of
the true per-step rewards per episode (never, e.g., the final x-position).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from torch import nn

from genil.config import PolicyConfig
from genil.demos import make_ppo, progress_callback
from genil.progress import Log
from genil.tasks import Task

RewardFn = Callable[[np.ndarray], np.ndarray]
Act = Callable[[np.ndarray], np.ndarray]


def batched_reward(model) -> RewardFn:
    """A :class:`~genil.reward.RewardModel` as a VecEnv-step reward: (n_envs, *obs_shape) -> (n_envs,).

    For MLP rewards the layers' weights are copied into numpy once and the
    ensemble mean is a handful of matmuls: with one or a few states per call,
    torch's module dispatch would cost more than the environment step. Other
    nets use ``model.per_step_rewards``. Both give the ensemble MEAN (tested
    equal to float32 precision).
    """
    if model.kind != "mlp":
        return model.per_step_rewards
    members = []
    for member in model.members:
        linear = [layer for layer in member.net if isinstance(layer, nn.Linear)]
        members.append([
            (layer.weight.detach().numpy().T.copy(), None if layer.bias is None else layer.bias.detach().numpy().copy())
            for layer in linear
        ])

    def reward(states: np.ndarray) -> np.ndarray:
        inputs = np.asarray(states, dtype=np.float32).reshape(len(states), -1)
        total = np.zeros(len(states), dtype=np.float32)
        for layers in members:
            x = inputs
            for depth, (weight, bias) in enumerate(layers):
                x = x @ weight
                if bias is not None:
                    x += bias
                if depth < len(layers) - 1:
                    np.maximum(x, 0.0, out=x)
            total += x[:, 0]
        return total / len(members)

    return reward


class LearnedRewardVecEnv(VecEnvWrapper):
    """A VecEnv whose reward is ``reward_fn(next_states)``: (n_envs, *obs_shape) -> (n_envs,)."""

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
        # Running count / mean / M2 of the discounted learned return (Welford, as plain floats:
        # numpy reductions on an array of one or a few values cost more than the env step).
        self.return_count, self.return_mean, self.return_m2 = 0, 0.0, 0.0
        self.discounted_return = np.zeros(venv.num_envs)
        self._actions: np.ndarray | None = None

    def reset(self) -> np.ndarray:
        self.discounted_return[:] = 0.0
        return self.venv.reset()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions
        self.venv.step_async(actions)

    def step_wait(self):
        obs, true_reward, dones, infos = self.venv.step_wait()
        arrived = obs
        if dones.any():
            arrived = obs.copy()
            for i in np.flatnonzero(dones):
                arrived[i] = infos[i]["terminal_observation"]
        reward = np.asarray(self.reward_fn(arrived), dtype=np.float64).reshape(self.num_envs)
        if self.control_cost_weight:
            actions = np.asarray(self._actions, dtype=np.float64).reshape(self.num_envs, -1)
            reward = reward - self.control_cost_weight * np.square(actions).sum(axis=1)
        for info, value in zip(infos, true_reward, strict=False):
            info["true_reward"] = float(value)
        if self.normalize:
            self.discounted_return = self.discounted_return * self.gamma + reward
            for value in self.discounted_return.tolist():
                self.return_count += 1
                delta = value - self.return_mean
                self.return_mean += delta / self.return_count
                self.return_m2 += delta * (value - self.return_mean)
            reward = reward / np.sqrt(self.return_m2 / self.return_count + self.epsilon)
            self.discounted_return[dones] = 0.0
        return obs, reward.astype(np.float32), dones, infos


def train_policy(
    task: Task,
    config: PolicyConfig,
    seed: int,
    log: Log,
    reward_fn: RewardFn | None = None,
):
    """PPO for ``config.updates`` updates on ``reward_fn`` (the true reward when None)."""
    venv = task.make_vec_env(config.n_envs, seed, max_episode_steps=config.max_episode_steps)
    if reward_fn is not None:
        venv = LearnedRewardVecEnv(
            venv,
            reward_fn,
            control_cost_weight=config.control_cost_weight if task.domain == "mujoco" else 0.0,
            normalize=config.normalize_reward,
            gamma=config.ppo.gamma,
        )
    model = make_ppo(task, venv, config.ppo, seed)
    model.learn(total_timesteps=config.timesteps, callback=progress_callback(
        f"PPO {task.name}", config.updates, log, steps_per_update=config.steps_per_update))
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
    obs = venv.reset()
    episode_return, episode_length = 0.0, 0
    while len(returns) < n_episodes:
        obs, reward, done, _ = venv.step(act(obs))
        episode_return += float(reward[0])
        episode_length += 1
        if done[0]:
            returns.append(episode_return)
            lengths.append(episode_length)
            episode_return, episode_length = 0.0, 0
    venv.close()
    return Evaluation(np.asarray(returns), np.asarray(lengths))
