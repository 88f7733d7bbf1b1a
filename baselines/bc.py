"""Behaviour cloning on the good demo's (state, action) pairs; the policy is the result."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from genil.configuration.config import ExperimentConfig
from genil.core.cloning import BCConfig, train_bc
from genil.core.data import Demonstrations
from genil.core.tasks import Task
from genil.infra.progress import Log
from genil.methods.base import LearnedPolicy


class BC:
    name = "bc"
    observation_only = False
    sections = ("bc",)
    config_sections: ClassVar[dict[str, type]] = {"bc": BCConfig}

    @staticmethod
    def preset_values(preset: str, task: Task) -> dict[str, dict[str, Any]]:
        """Fewer epochs at ``smoke``; the dataclass defaults (50 epochs) otherwise."""
        if preset == "smoke":
            return {"bc": dict(epochs=5 if task.domain == "mujoco" else 2)}
        return {}

    def fit(self, demos: Demonstrations, task: Task, config: ExperimentConfig, rng: np.random.Generator, log: Log) -> LearnedPolicy:
        log(f"{task.name}: behaviour cloning on the good demo ({len(demos.good)} steps)")
        return LearnedPolicy(train_bc(demos.good, task, config.bc, rng))
