"""T-REX (Brown et al., 2019) in the paper's limited-data setting.

The two demos ranked by their order only (bad below good): one ranked pair
of trajectories, the same snippet sampler and the same reward learner as
GenIL. Observation only.
"""

from __future__ import annotations

import numpy as np

from genil.configuration.config import ExperimentConfig
from genil.core.data import StateOnlyDemos
from genil.core.ranking import RankedSet
from genil.core.tasks import Task
from genil.infra.progress import Log
from genil.methods.base import LearnedReward, learn_reward


class TREX:
    name = "trex"
    observation_only = True
    sections = ("snippets", "reward")

    def fit(self, demos: StateOnlyDemos, task: Task, config: ExperimentConfig, rng: np.random.Generator, log: Log) -> LearnedReward:
        ranked = RankedSet.from_observations([demos.bad, demos.good], [0.0, 1.0], origins=["demo", "demo"],
                                             terminated=[demos.bad_terminated, demos.good_terminated])
        return learn_reward(ranked, task, config, rng, log)
