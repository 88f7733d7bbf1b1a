"""Policy learning on a learned reward, and evaluation on the true return.

PPO sees the learned reward through :class:`genil.rl.learned_reward_env.LearnedRewardVecEnv`
(one batched reward pass per rollout, scaled as ``policy.reward_scaling`` says).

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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.vec_env import VecNormalize

from genil.configuration.config import PolicyConfig
from genil.core.tasks import Task
from genil.infra.devices import selected_device
from genil.infra.progress import Log
from genil.infra.store import atomic_write, write_json
from genil.rl.learned_reward_env import LearnedRewardVecEnv, RelabelRollout, RewardFn
from genil.rl.ppo import make_ppo, progress_callback
from genil.rl.rollouts import Act, episode_steps

LATE_FRACTION = 0.2
"""The share of training, at its end, over which a run's PPO reward level is averaged (the trained policy's)."""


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
    reward_per_step: list[float] = field(default_factory=list)  # per rollout, in PPO's units; empty on the true reward

    def late_reward_per_step(self, fraction: float = LATE_FRACTION) -> float | None:
        """Mean PPO reward per env step over the last ``fraction`` of the rollouts (at least one); None on the
        true reward."""
        if not self.reward_per_step:
            return None
        late = self.reward_per_step[-max(1, int(np.ceil(fraction * len(self.reward_per_step)))):]
        return float(np.mean(late))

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
    reward PPO sees (its ``Monitor`` below still records true returns). With
    ``config.fixed_horizon_training`` a fall does not end a training episode.
    """
    venv = task.make_vec_env(config.n_envs, seed, max_episode_steps=config.max_episode_steps,
                             terminate=not config.fixed_horizon_training)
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
    return TrainedPolicy(model, normalizer, curve.episodes, learned_env.reward_per_step if learned_env else [])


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
