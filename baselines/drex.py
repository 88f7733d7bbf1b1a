"""D-REX (Brown et al., 2020): rankings made automatically by noise injection.

1. Behaviour cloning on the good demo (MLP for MuJoCo, Nature CNN for Atari).
2. Roll the BC policy out at each noise level eps (``drex.noise_levels``):
   with probability eps an action is replaced by a uniformly random one.
3. Rank the rollouts by noise, less noise ranking higher (rank = position of
   the level in the list sorted from most to least noise), then the T-REX
   learner shared with GenIL.

The demos themselves are not added to the ranking: only noise decides it.
D-REX needs actions (for BC) and environment interaction (for the rollouts).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from genil.configuration.config import ExperimentConfig
from genil.core.cloning import BCConfig, train_bc
from genil.core.data import Demonstrations
from genil.core.ranking import RankedSet
from genil.core.tasks import Task
from genil.infra.checks import bounded, check_fields
from genil.infra.errors import require
from genil.infra.progress import Log
from genil.infra.seeding import child_seed
from genil.methods.base import LearnedReward, learn_reward
from genil.rl.rollouts import record_episodes


@dataclass(frozen=True)
class DrexConfig:
    """The ``drex`` section: D-REX's automatically ranked rollouts, the BC policy with action noise.

    Noise ``eps`` means: with probability eps take a uniformly random action
    (epsilon-greedy for discrete actions, a uniform random action for
    continuous ones). Less noise ranks higher.
    """

    noise_levels: tuple[float, ...] = bounded((1.0, 0.75, 0.5, 0.25, 0.02), ge=0, le=1)  # eps of each rank, worst first
    rollouts_per_level: int = bounded(5, ge=1)  # noisy BC rollouts per noise level
    max_episode_steps: int | None = bounded(None, ge=1)  # a rollout's horizon (None: the env's)

    def __post_init__(self) -> None:
        check_fields(self, "drex")
        require(len(self.noise_levels) >= 2, "drex.noise_levels", "needs at least 2 levels")
        require(len(set(self.noise_levels)) == len(self.noise_levels), "drex.noise_levels", "must be distinct")


class DREX:
    name = "drex"
    observation_only = False
    sections = ("bc", "drex", "snippets", "reward")
    config_sections: ClassVar[dict[str, type]] = {"bc": BCConfig, "drex": DrexConfig}

    @staticmethod
    def preset_values(preset: str, task: Task) -> dict[str, dict[str, Any]]:
        """Three noise levels and short rollouts at ``smoke``; fewer rollouts per level at ``small``."""
        mujoco = task.domain == "mujoco"
        if preset == "smoke":
            return {"drex": dict(noise_levels=(1.0, 0.5, 0.02), rollouts_per_level=2 if mujoco else 1,
                                 max_episode_steps=200 if mujoco else 150)}
        if preset == "small":
            return {"drex": dict(rollouts_per_level=3) if mujoco else dict(rollouts_per_level=2, max_episode_steps=2000)}
        return {}

    def fit(self, demos: Demonstrations, task: Task, config: ExperimentConfig, rng: np.random.Generator, log: Log) -> LearnedReward:
        policy = train_bc(demos.good, task, config.bc, rng)
        levels = sorted(config.drex.noise_levels, reverse=True)
        observations, ranks, origins, terminated, returns = [], [], [], [], {}
        for rank, noise in enumerate(levels):
            venv = task.make_vec_env(1, child_seed(rng), max_episode_steps=config.drex.max_episode_steps)
            episodes = record_episodes(
                venv,
                lambda obs, eps=noise: policy.act(obs, eps, rng),
                config.drex.rollouts_per_level,
                label=f"noise={noise}",
            )
            venv.close()
            observations += [t.observations for t in episodes]
            ranks += [float(rank)] * len(episodes)
            origins += [f"noise={noise}"] * len(episodes)
            terminated += [t.terminated for t in episodes]
            returns[str(noise)] = [t.episode_return for t in episodes]
        log(f"{task.name}: D-REX rollouts at noise {levels}")
        ranked = RankedSet.from_observations(observations, ranks, origins=origins, terminated=terminated)
        # The rollouts' true returns are logged for diagnosis only; the learner never sees them.
        return learn_reward(ranked, task, config, rng, log, {"rollout_true_returns": returns})
