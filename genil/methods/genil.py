"""GenIL: the two demos bred into K ranked offspring by the genetic algorithm, then the shared T-REX reward learner."""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import numpy as np

from genil.configuration.config import ExperimentConfig
from genil.core.data import StateOnlyDemos
from genil.core.genetic import GeneticConfig, breed, initial_ranked_set
from genil.core.tasks import Task
from genil.infra.progress import Log
from genil.methods.base import LearnedReward, learn_reward


class GenIL:
    """GenIL: the two demos bred into K ranked offspring by the GA, then the T-REX loss."""

    name = "genil"
    observation_only = True
    sections = ("genetic", "snippets", "reward")
    config_sections: ClassVar[dict[str, type]] = {"genetic": GeneticConfig}

    @staticmethod
    def preset_values(preset: str, task: Task) -> dict[str, dict[str, Any]]:
        """``smoke`` breeds fewer offspring; ``small`` and ``paper`` use the paper's GA (the dataclass defaults)."""
        if preset != "smoke":
            return {}
        if task.domain == "mujoco":
            return {"genetic": dict(n_offspring=12, n_ranks=6, crossover_step=9)}
        return {"genetic": dict(n_offspring=6, n_ranks=4, crossover_step=9)}

    def fit(self, demos: StateOnlyDemos, task: Task, config: ExperimentConfig, rng: np.random.Generator, log: Log) -> LearnedReward:
        initial = initial_ranked_set(demos.bad, demos.good, config.genetic, (demos.bad_terminated, demos.good_terminated))
        ranked, genetic_log = breed(initial, config.genetic, rng)
        log(f"{task.name}: GA accepted {len(ranked.trajectories) - 2} offspring in {genetic_log.attempts} attempts")
        return learn_reward(ranked, task, config, rng, log, {"genetic": dataclasses.asdict(genetic_log)})
