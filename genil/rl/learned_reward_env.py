"""The learned reward as PPO sees it: a VecEnv wrapper and the callback that relabels each rollout.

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

How the learned reward is scaled is ``policy.reward_scaling``:

* ``return_std`` (default): the ensemble-mean reward divided by a running
  estimate of the std of its discounted return, updated step by step in time
  order (as SB3's ``VecNormalize`` does for rewards; no mean is subtracted,
  so its sign survives).
* ``step_std_clip``, the T-REX reference code's MuJoCo wrapper
  (``VecTFPreferenceRewardNormalized``): each ensemble member's per-step
  reward divided by the running std of that member's per-step rewards (SB3
  ``RunningMeanStd``, its mean not subtracted), clipped to +-10, then
  averaged over members. The reference updates the running std with each
  env step's rewards before scaling that step; here the rewards are computed
  once per rollout, so each member's statistics are updated with the whole
  rollout's rewards in one ``RunningMeanStd.update`` and every step of the
  rollout is scaled by the std after it. After the first rollout the two
  differ little (a rollout moves the std estimate of all rewards so far
  only a little); in the first rollout the reference scales early steps by
  the std of a handful of rewards (and so clips more). Two further
  differences are on purpose: the reference adds ``r_hat / n_models`` of
  only its last member (a bug; here every member counts), and it rewards
  the observation after a reset at an episode's end (here: the arrival
  state).
* ``none``: the ensemble-mean reward as learned.

Then, *after* scaling, on MuJoCo an optional control cost ``-w * ||a||^2``
(``policy.control_cost_weight``, the reference code's ``ctrl_coeff``; off by
default) and ``policy.alive_bonus`` (default 0) are added, as in the
reference wrappers. (Before this order was fixed, the control cost was
subtracted before scaling, so it was scaled along with the learned reward.)
The true reward is kept in ``info["true_reward"]`` and the ``Monitor`` below
the wrapper still records true episode returns.

The reward's level in the units PPO sees is kept too: the mean reward per env
step of each rollout, after scaling, control cost and bonus
(:attr:`LearnedRewardVecEnv.reward_per_step`). On a task that terminates, a
positive level pays PPO for staying alive and a negative one for falling:
the preferences fix it only with ``snippets.termination = "absorbing"``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from genil.configuration.config import REWARD_SCALINGS
from genil.infra.errors import ConfigError

RewardFn = Callable[[np.ndarray], np.ndarray]
CLIP_STEP_REWARD = 10.0  # step_std_clip: the reference wrapper's clip of each member's scaled reward


class LearnedRewardVecEnv(VecEnvWrapper):
    """A VecEnv that records arrival states and actions and returns reward 0; see :meth:`pop_rewards`.

    ``reward_fn``: (n, *obs_shape) -> (n,) or (n_members, n), the learned
    reward of n states (per ensemble member). ``scaling``: one of
    :data:`genil.configuration.config.REWARD_SCALINGS`.
    """

    def __init__(
        self,
        venv: VecEnv,
        reward_fn: RewardFn,
        *,
        scaling: str = "return_std",
        control_cost_weight: float = 0.0,
        alive_bonus: float = 0.0,
        gamma: float = 0.99,
        epsilon: float = 1e-8,
    ):
        super().__init__(venv)
        if scaling not in REWARD_SCALINGS:
            raise ConfigError(f"reward scaling {scaling!r} is not one of {', '.join(REWARD_SCALINGS)}")
        self.reward_fn = reward_fn
        self.scaling = scaling
        self.control_cost_weight = control_cost_weight
        self.alive_bonus = alive_bonus
        self.gamma = gamma
        self.epsilon = epsilon
        # Not SB3's RunningMeanStd: it gives the std per batch, not after each step, and its count-1e-4 prior shifts it.
        # Running count, sum and sum of squares (float64) of every env's discounted learned return so far,
        # taken about a fixed shift (the first step's mean return) so the variance does not cancel.
        self.return_count, self.return_sum, self.return_sumsq = 0, 0.0, 0.0
        self.return_shift: float | None = None
        self.discounted_return = np.zeros(venv.num_envs)
        self.member_rms: list[RunningMeanStd] = []  # step_std_clip: one per ensemble member, made on first use
        self.episode_learned = np.zeros(venv.num_envs)  # unscaled learned return of each env's episode so far
        self._finished_learned: list[float] = []
        self.reward_per_step: list[float] = []  # per rollout: the mean reward PPO got per env step
        self._actions: np.ndarray | None = None
        self._arrived: list[np.ndarray] = []
        self._step_actions: list[np.ndarray] = []
        self._dones: list[np.ndarray] = []

    def reset(self) -> np.ndarray:
        self.discounted_return[:] = 0.0
        self.episode_learned[:] = 0.0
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
        """The rewards PPO gets for the steps since the last call: (n_steps, n_envs), float32.

        One ``reward_fn`` call over all n_steps * n_envs recorded states, then
        scaling, control cost and alive bonus; the record is then cleared.
        """
        n_steps = len(self._arrived)
        if not n_steps:
            return np.zeros((0, self.num_envs), dtype=np.float32)
        states = np.concatenate(self._arrived)  # (n_steps * n_envs, *obs_shape), step-major
        members = np.atleast_2d(np.asarray(self.reward_fn(states), dtype=np.float64))
        members = members.reshape(len(members), n_steps, self.num_envs)
        learned, dones = members.mean(axis=0), np.stack(self._dones)
        self._record_episodes(learned, dones)
        if self.scaling == "step_std_clip":
            reward = self._scaled_per_member(members)
        elif self.scaling == "return_std":
            reward = learned / self._running_return_std(learned, dones)
        else:
            reward = learned
        if self.control_cost_weight:
            reward = reward - self.control_cost_weight * np.square(np.stack(self._step_actions)).sum(axis=2)
        reward = reward + self.alive_bonus
        self.reward_per_step.append(float(reward.mean()))
        self._clear_record()
        return reward.astype(np.float32)

    def pop_finished_learned_returns(self) -> list[float]:
        """Unscaled learned returns of the episodes that ended up to the last :meth:`pop_rewards`, in the order
        they ended (step, then env index); cleared."""
        finished, self._finished_learned = self._finished_learned, []
        return finished

    def _record_episodes(self, learned: np.ndarray, dones: np.ndarray) -> None:
        """Add (n_steps, n_envs) learned rewards to each env's episode return; log the episodes that end."""
        running = self.episode_learned
        for t in range(len(learned)):
            running += learned[t]
            for i in np.flatnonzero(dones[t]):
                self._finished_learned.append(float(running[i]))
                running[i] = 0.0

    def _clear_record(self) -> None:
        for record in (self._arrived, self._step_actions, self._dones):
            record.clear()

    def _scaled_per_member(self, members: np.ndarray) -> np.ndarray:
        """step_std_clip: (n_members, n_steps, n_envs) -> the mean of each member's clipped r / std: (n_steps, n_envs)."""
        if not self.member_rms:
            self.member_rms = [RunningMeanStd(shape=()) for _ in range(len(members))]
        scaled = np.empty_like(members)
        for k, (rms, reward) in enumerate(zip(self.member_rms, members, strict=True)):
            rms.update(reward.reshape(-1))
            scaled[k] = np.clip(reward / np.sqrt(rms.var + self.epsilon), -CLIP_STEP_REWARD, CLIP_STEP_REWARD)
        return scaled.mean(axis=0)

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
