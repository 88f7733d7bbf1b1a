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

With ``policy.normalize_observations`` (MuJoCo only) the policy sees its
observations through SB3's ``VecNormalize(norm_obs=True, norm_reward=False)``
*outside* the learned-reward wrapper, so the reward net still sees raw states;
the statistics are saved beside each model (``vecnormalize_<k>.pkl``) and used
frozen in evaluation (:class:`TrainedPolicy`). The T-REX reference code wraps
its reward wrapper in baselines' ``VecNormalize`` with returns normalised too,
i.e. scales the (already scaled) reward once more by a discounted-return std;
that second scaling is not reproduced.

Every finished training episode is logged (:class:`EpisodeCurve`): its true
return and length from the ``Monitor``, and its learned return, the sum of
the unscaled ensemble-mean learned reward over its arrival states (no
scaling, control cost or bonus: the learned reward's own units), known at the
end of the rollout it ended in. These are the over-optimisation curves.

Evaluation always uses a fresh env with its own seed and reports the sum of
the true per-step rewards per episode (never, e.g., the final x-position).
"""

from __future__ import annotations

import pickle
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecNormalize

from genil.configuration.config import REWARD_SCALINGS, PolicyConfig
from genil.core.tasks import Task
from genil.infra.devices import selected_device
from genil.infra.errors import ConfigError
from genil.infra.progress import Log
from genil.infra.store import atomic_write, write_json
from genil.pipeline.rollouts import Act, episode_steps, make_ppo, progress_callback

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


class EpisodeCurve(BaseCallback):
    """Logs every finished training episode; ``episodes`` then holds one dict per episode, in order.

    ``update``: PPO updates done when it ended; ``env_step``: env steps (all
    envs) so far; ``length`` and ``true_return``: from the ``Monitor``;
    ``learned_return``: from ``venv`` (None when PPO trains on the true reward).
    Must run after :class:`RelabelRollout`, which computes the learned rewards.
    """

    def __init__(self, venv: LearnedRewardVecEnv | None):
        super().__init__()
        self.venv = venv
        self.episodes: list[dict] = []
        self._pending: list[dict] = []
        self._updates = -1

    def _on_rollout_start(self) -> None:
        self._updates += 1

    def _on_step(self) -> bool:
        for info, done in zip(self.locals["infos"], self.locals["dones"], strict=True):
            if done:
                episode = info["episode"]
                self._pending.append({"update": self._updates, "env_step": int(self.num_timesteps), "length": int(episode["l"]),
                                      "true_return": float(episode["r"]), "learned_return": None})
        return True

    def _on_rollout_end(self) -> None:
        if self.venv is not None:
            learned = self.venv.pop_finished_learned_returns()
            if len(learned) != len(self._pending):
                raise RuntimeError(f"{len(learned)} learned returns for {len(self._pending)} finished episodes")
            for episode, value in zip(self._pending, learned, strict=True):
                episode["learned_return"] = value
        self.episodes += self._pending
        self._pending = []


@dataclass
class TrainedPolicy:
    """A trained PPO ``model`` and, with ``policy.normalize_observations``, its observation statistics.

    ``obs_normalizer`` is the training ``VecNormalize``, frozen (``training=False``)
    once training ends; :meth:`act` feeds the policy observations normalised by it.
    """

    model: PPO
    obs_normalizer: VecNormalize | None = None
    episodes: list[dict] = field(default_factory=list)  # the training curve, see EpisodeCurve

    def act(self, deterministic: bool) -> Act:
        """obs (n_envs, *obs_shape), raw as the env gives them -> actions (n_envs, *action_shape)."""
        model, normalizer = self.model, self.obs_normalizer
        if normalizer is None:
            return lambda obs: model.predict(obs, deterministic=deterministic)[0]
        return lambda obs: model.predict(normalizer.normalize_obs(obs), deterministic=deterministic)[0]

    def save(self, directory: Path, index: int) -> None:
        """``curve_<index>.json`` (the training curve), ``ppo_<index>.zip`` and, if normalised,
        ``vecnormalize_<index>.pkl`` (SB3's pickle), each atomically."""
        write_json(Path(directory) / f"curve_{index}.json", self.episodes)
        if self.obs_normalizer is not None:
            atomic_write(Path(directory) / f"vecnormalize_{index}.pkl", self.obs_normalizer.save)
        atomic_write(Path(directory) / f"ppo_{index}.zip", self.model.save)

    @classmethod
    def load(cls, directory: Path, index: int) -> TrainedPolicy:
        """The policy :meth:`save` wrote (not its curve); the statistics come back frozen."""
        directory = Path(directory)
        model = PPO.load(directory / f"ppo_{index}.zip", device=selected_device())
        stats = directory / f"vecnormalize_{index}.pkl"
        if not stats.is_file():
            return cls(model)
        with stats.open("rb") as handle:
            normalizer = pickle.load(handle)  # VecNormalize.load without attaching an env: only its statistics are used
        normalizer.training = False
        return cls(model, normalizer)


def train_policy(
    task: Task,
    config: PolicyConfig,
    seed: int,
    log: Log,
    reward_fn: RewardFn | None = None,
) -> TrainedPolicy:
    """PPO for ``config.updates`` updates on ``reward_fn`` (the true reward when None).

    With ``config.normalize_observations`` the policy sees observations through
    a ``VecNormalize`` (observations only) *outside* the learned-reward
    wrapper, so the reward net still gets raw states. On the true reward with
    ``config.scale_true_reward`` the same ``VecNormalize`` also scales the
    reward PPO sees (its ``Monitor`` below still records true returns).
    """
    venv = task.make_vec_env(config.n_envs, seed, max_episode_steps=config.max_episode_steps)
    callbacks = [progress_callback(f"PPO {task.name}", config.updates, log, steps_per_update=config.steps_per_update)]
    learned_env = None
    if reward_fn is not None:
        venv = learned_env = LearnedRewardVecEnv(
            venv,
            reward_fn,
            scaling=config.reward_scaling,
            control_cost_weight=config.control_cost_weight if task.domain == "mujoco" else 0.0,
            alive_bonus=config.alive_bonus,
            gamma=config.ppo.gamma,
        )
        callbacks.insert(0, RelabelRollout(venv))
    curve = EpisodeCurve(learned_env)
    callbacks.append(curve)
    scale_reward = reward_fn is None and config.scale_true_reward
    if config.normalize_observations or scale_reward:
        venv = VecNormalize(venv, norm_obs=config.normalize_observations, norm_reward=scale_reward,
                            gamma=config.ppo.gamma)
    model = make_ppo(task, venv, config.ppo, seed)
    model.learn(total_timesteps=config.timesteps, callback=CallbackList(callbacks))
    venv.close()
    normalizer = model.get_vec_normalize_env()
    if normalizer is not None:
        normalizer.training = False
    return TrainedPolicy(model, normalizer, curve.episodes)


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
