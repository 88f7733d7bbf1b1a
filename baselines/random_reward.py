"""Calibration: PPO on an untrained reward net of the task's kind, initialised from the run's rng.

Not a method: a lower reference for reading the methods' policy scores (what
PPO makes of a reward that was never fitted to the demos). The net is the one
the reward methods train (``config.reward`` sets its size and ensemble), with
the trained methods' small output initialisation; the policy stage scales it
like any learned reward.
"""

from __future__ import annotations

import numpy as np

from genil.configuration.config import ExperimentConfig
from genil.core.data import StateOnlyDemos
from genil.core.reward.model import RewardModel
from genil.core.reward.nets import make_reward_net
from genil.core.tasks import Task
from genil.infra.progress import Log
from genil.infra.seeding import child_seed
from genil.methods.base import LearnedReward


class RandomReward:
    name = "random_reward"
    observation_only = True
    sections = ("reward",)

    def fit(self, demos: StateOnlyDemos, task: Task, config: ExperimentConfig, rng: np.random.Generator, log: Log) -> LearnedReward:
        shape, mask = demos.observation_shape, task.frame_mask()
        seeds = [child_seed(rng) for _ in range(config.reward.ensemble_size)]
        members = [make_reward_net(task.reward_net, shape, mask, config.reward, seed) for seed in seeds]
        log(f"{task.name}: random-reward calibration: {len(members)} untrained {task.reward_net} net(s)")
        return LearnedReward(RewardModel(task.reward_net, shape, mask, config.reward, members),
                             {"trained": False, "init_seeds": seeds})
