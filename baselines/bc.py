"""Behaviour cloning on the good demo's (state, action) pairs; the policy is the result."""

from __future__ import annotations

import numpy as np

from genil.cloning import train_bc
from genil.config import ExperimentConfig
from genil.data import Demonstrations
from genil.methods import LearnedPolicy
from genil.progress import Log
from genil.tasks import Task


class BC:
    name = "bc"
    observation_only = False
    sections = ("bc",)

    def fit(self, demos: Demonstrations, task: Task, config: ExperimentConfig, rng: np.random.Generator, log: Log) -> LearnedPolicy:
        log(f"{task.name}: behaviour cloning on the good demo ({len(demos.good)} steps)")
        return LearnedPolicy(train_bc(demos.good, task, config.bc, rng))
