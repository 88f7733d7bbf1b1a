"""Calibration: PPO on the task's true reward, through the same policy stage and config.

Not a method: an upper reference for reading the methods' policy scores. Same
PPO settings, updates, envs (full episodes, unclipped rewards, as for PPO on a
learned reward) and evaluation as every reward method; only the reward differs.
"""

from __future__ import annotations

import numpy as np

from genil.configuration.config import ExperimentConfig
from genil.core.data import StateOnlyDemos
from genil.core.tasks import Task
from genil.infra.progress import Log
from genil.methods.base import TrueReward


class Oracle:
    name = "oracle"
    observation_only = True  # it reads nothing from the demos at all
    sections = ()

    def fit(self, demos: StateOnlyDemos, task: Task, config: ExperimentConfig, rng: np.random.Generator, log: Log) -> TrueReward:
        log(f"{task.name}: oracle calibration: PPO will train on the true reward")
        return TrueReward()
