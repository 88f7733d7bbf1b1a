"""Reward learning: reward nets, the T-REX pairwise loss and its trainer (see docs/design.md).

A reward net ``r_theta(s)`` maps one state to a scalar; a snippet's predicted
return is the sum of ``r_theta`` over its states, and the loss over a ranked
pair is the Bradley-Terry / softmax cross-entropy over the two returns.

Modules, one job each:

* :mod:`genil.core.reward.config`: :class:`RewardConfig`, the reward-learning settings.
* :mod:`genil.core.reward.nets`: the MLP (MuJoCo) and CNN (Atari) reward nets.
* :mod:`genil.core.reward.model`: :class:`RewardModel`, the ensemble, and its file format.
* :mod:`genil.core.reward.engine`: the T-REX loss and the distinct-state gradient engine.
* :mod:`genil.core.reward.training`: :func:`train_reward`, the per-member training loop.

Every public name is importable from ``genil.core.reward``.
"""

from genil.core.reward.config import (
    DEFAULT_MAX_STATES,
    KINDS,
    PRECISIONS,
    RewardConfig,
    RewardKind,
    cpu_has_amx,
)
from genil.core.reward.engine import (
    GRAD_FLOOR,
    StepStats,
    accumulate_pair_gradients,
    pair_accuracy,
    snippet_returns,
    trex_loss,
    unique_with_inverse,
)
from genil.core.reward.model import FILE_FORMAT, FILE_VERSION, RewardModel
from genil.core.reward.nets import CNN_FC_HIDDEN, CNN_FILTERS, OUTPUT_INIT_SCALE, CnnReward, MlpReward, make_reward_net
from genil.core.reward.training import EpochRecord, TrainingProgress, TrainingReport, train_reward

__all__ = [
    "CNN_FC_HIDDEN",
    "CNN_FILTERS",
    "DEFAULT_MAX_STATES",
    "FILE_FORMAT",
    "FILE_VERSION",
    "GRAD_FLOOR",
    "KINDS",
    "OUTPUT_INIT_SCALE",
    "PRECISIONS",
    "CnnReward",
    "EpochRecord",
    "MlpReward",
    "RewardConfig",
    "RewardKind",
    "RewardModel",
    "StepStats",
    "TrainingProgress",
    "TrainingReport",
    "accumulate_pair_gradients",
    "cpu_has_amx",
    "make_reward_net",
    "pair_accuracy",
    "snippet_returns",
    "train_reward",
    "trex_loss",
    "unique_with_inverse",
]
