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

import numpy as np

from genil.cloning import train_bc
from genil.config import ExperimentConfig
from genil.data import Demonstrations
from genil.methods import LearnedReward, learn_reward
from genil.progress import Log
from genil.ranking import RankedSet
from genil.rollouts import record_episodes
from genil.seeding import child_seed
from genil.tasks import Task


class DREX:
    name = "drex"
    observation_only = False
    sections = ("bc", "drex", "snippets", "reward")

    def fit(self, demos: Demonstrations, task: Task, config: ExperimentConfig, rng: np.random.Generator, log: Log) -> LearnedReward:
        policy = train_bc(demos.good, task, config.bc, rng)
        levels = sorted(config.drex.noise_levels, reverse=True)
        observations, ranks, origins, returns = [], [], [], {}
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
            returns[str(noise)] = [t.episode_return for t in episodes]
        log(f"{task.name}: D-REX rollouts at noise {levels}")
        ranked = RankedSet.from_observations(observations, ranks, origins=origins)
        # The rollouts' true returns are logged for diagnosis only; the learner never sees them.
        return learn_reward(ranked, task, config, rng, log, {"rollout_true_returns": returns})
