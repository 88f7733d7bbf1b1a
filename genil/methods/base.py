"""The Method interface, what a fit returns, and the reward learner every reward method shares.

Every method has the same ``fit(demos, task, config, rng, log) -> Learned``.
Methods that learn from observation only (``observation_only = True``: GenIL,
T-REX) are handed a :class:`~genil.core.data.StateOnlyDemos`, which holds the two
demos' states and nothing else; the others (BC, D-REX) get
:class:`~genil.core.data.Demonstrations` with actions. No method ever sees the
unseen evaluation trajectories or the true rewards of the demos.

A :class:`LearnedReward` goes through the extrapolation metrics and PPO; a
:class:`LearnedPolicy` is evaluated directly; a :class:`TrueReward` (the
``oracle`` calibration method) goes through PPO on the task's own reward.
That is the whole evaluation path; there is no per-method glue.

The :data:`CALIBRATION` methods (``oracle``: PPO on the true reward;
``random_reward``: PPO on an untrained reward net) are references for reading
the others' policy scores, run through the same policy stage and config;
views show them apart, never ranked with the methods.

The registry (:mod:`genil.methods.registry`) maps names to
``module:Class`` strings resolved on first use, so no ``genil`` module imports
``baselines`` statically (the registry loads them by name at run time). A new method is one file with a class like :class:`genil.methods.genil.GenIL` plus
one line in :data:`~genil.methods.registry.REGISTRY`: the class owns its config
(``config_sections``: section name -> frozen dataclass, which becomes part of
every :class:`~genil.configuration.config.ExperimentConfig` and takes ``--set
section.field=value``) and its presets (``preset_values(preset, task)``:
section -> field values for that preset size and task).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np
import torch

from genil.configuration.config import ExperimentConfig
from genil.core.cloning import ClonedPolicy
from genil.core.data import Demonstrations, StateOnlyDemos
from genil.core.ranking import RankedSet
from genil.core.reward.model import RewardModel
from genil.core.reward.training import train_reward
from genil.core.snippets import sample_snippet_pairs
from genil.core.tasks import Task
from genil.infra.devices import selected_device
from genil.infra.errors import DataError
from genil.infra.progress import Log


@dataclass
class LearnedReward:
    """A learned reward ``model`` (per-state reward, ensemble-averaged) and how it was made."""

    model: RewardModel
    report: dict[str, Any] = field(default_factory=dict)

    def save(self, directory: Path) -> None:
        self.model.save(Path(directory) / "reward.pt")


@dataclass
class LearnedPolicy:
    """A policy learned directly from the demos (BC): ``policy.act(obs)``."""

    policy: ClonedPolicy
    report: dict[str, Any] = field(default_factory=dict)

    def save(self, directory: Path) -> None:
        from genil.infra.store import atomic_write

        atomic_write(Path(directory) / "policy.pt", lambda tmp: torch.save(self.policy, tmp))


TRUE_REWARD = "true"


@dataclass
class TrueReward:
    """No learned reward: PPO trains on the task's own reward (the ``oracle`` calibration)."""

    report: dict[str, Any] = field(default_factory=lambda: {"reward": TRUE_REWARD})

    def save(self, directory: Path) -> None:
        """Nothing to save: ``fit.json`` (this report) says it all."""


Learned = LearnedReward | LearnedPolicy | TrueReward


def load_learned(directory: Path, report: dict[str, Any]) -> Learned | None:
    """What a finished fit saved in ``directory``, or None when nothing (valid) is there."""
    directory = Path(directory)
    if report.get("reward") == TRUE_REWARD:
        return TrueReward(report)
    if (directory / "reward.pt").is_file():
        try:
            return LearnedReward(RewardModel.load(directory / "reward.pt"), report)
        except DataError:
            return None
    if (directory / "policy.pt").is_file():
        try:
            return LearnedPolicy(torch.load(directory / "policy.pt", weights_only=False), report)
        except Exception:  # noqa: BLE001 - any unreadable cache entry is recomputed
            return None
    return None


class Method(Protocol):
    """What every method implements.

    Optional, for a method with its own knobs: ``config_sections: ClassVar[dict[str, type]]``
    (its config dataclasses by section name) and ``preset_values(preset: str, task: Task) ->
    dict[str, dict]`` (their values per preset; absent fields keep the dataclass defaults).
    """

    name: ClassVar[str]
    observation_only: ClassVar[bool]
    sections: ClassVar[tuple[str, ...]]  # config sections that change its result (the run's cache key)

    def fit(
        self,
        demos: StateOnlyDemos | Demonstrations,
        task: Task,
        config: ExperimentConfig,
        rng: np.random.Generator,
        log: Log,
    ) -> Learned: ...


def learn_reward(
    ranked: RankedSet,
    task: Task,
    config: ExperimentConfig,
    rng: np.random.Generator,
    log: Log,
    report: dict[str, Any] | None = None,
) -> LearnedReward:
    """Ranked set -> snippet pairs -> T-REX loss: the reward learner every reward method shares."""
    pairs = sample_snippet_pairs(ranked, config.snippets, rng)
    log(f"{task.name}: {len(pairs)} snippet pairs from {len(ranked.trajectories)} ranked trajectories")
    model, training = train_reward(
        ranked, pairs, task.reward_net, ranked.pool.shape[1:], task.frame_mask(), config.reward, rng, log,
        device=selected_device(),
    )
    report = dict(report or {})
    report["ranked_trajectories"] = [
        {"origin": t.origin, "length": len(t), "mean_rank": t.mean_rank} for t in ranked.trajectories
    ]
    report["training"] = dataclasses.asdict(training)
    report["n_pairs"] = len(pairs)
    return LearnedReward(model, report)
