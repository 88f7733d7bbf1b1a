"""The sabotages the CI guard must catch: each breaks one method's defining step while a measurement runs.

:data:`SABOTAGES` names each with the methods it applies to; :mod:`tools.regression_guard` measures every
guarded method under each of its sabotages, and the floors file records which sabotages each band catches.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from unittest import mock

import numpy as np


def _derangement(n: int, rng) -> list[int]:
    """A seeded permutation of range(n) that moves every element (n >= 2)."""
    while True:
        perm = [int(i) for i in rng.permutation(n)]
        if all(p != i for i, p in enumerate(perm)):
            return perm


@contextlib.contextmanager
def shuffled_ranks(seed: int = 0) -> Iterator[None]:
    """Every ranked trajectory gets another one's rank before snippet pairs are labelled.

    Wraps the snippet sampler the shared reward learner calls
    (``genil.methods.base.sample_snippet_pairs``), so GenIL, T-REX and D-REX all learn
    from labels that carry no (T-REX: inverted) information. Trajectory i gets
    the constant per-step rank of trajectory ``perm[i]``, a derangement.
    """
    import genil.methods.base
    from genil.core.ranking import RankedSet, RankedTrajectory

    original = genil.methods.base.sample_snippet_pairs

    def sample(ranked, config, rng):
        perm = _derangement(len(ranked.trajectories), np.random.default_rng(seed))
        shuffled = RankedSet(
            pool=ranked.pool,
            trajectories=tuple(
                RankedTrajectory(t.indices, np.full(len(t), ranked.trajectories[p].mean_rank), t.origin,
                                 terminated=t.terminated)
                for t, p in zip(ranked.trajectories, perm, strict=True)
            ),
        )
        return original(shuffled, config, rng)

    with mock.patch.object(genil.methods.base, "sample_snippet_pairs", sample):
        yield


@contextlib.contextmanager
def zero_learning_rate() -> Iterator[None]:
    """The reward trainer's Adam optimiser runs with learning rate 0: the net stays at its seeded initialisation.

    ``reward.learning_rate`` must be > 0 by validation, so the optimiser class the trainer builds
    (``torch.optim.Adam``) is replaced by one that forces ``lr=0``.
    """
    import torch

    class FrozenAdam(torch.optim.Adam):
        def __init__(self, params, lr=0.0, **kwargs):
            super().__init__(params, lr=0.0, **kwargs)

    with mock.patch.object(torch.optim, "Adam", FrozenAdam):
        yield


@contextlib.contextmanager
def flipped_labels() -> Iterator[None]:
    """The training loss reads every pair's label inverted (a sign slip in the T-REX loss).

    Patches ``genil.core.reward.engine.trex_loss`` to score ``1 - labels``: the learner fits the reverse
    order, while the held-out pair accuracy is still scored against the true labels.
    """
    import genil.core.reward.engine as engine

    original = engine.trex_loss

    def loss(returns, labels):
        return original(returns, 1 - labels)

    with mock.patch.object(engine, "trex_loss", loss):
        yield


@contextlib.contextmanager
def no_offspring() -> Iterator[None]:
    """GenIL's genetic step removed: ``breed`` returns the two demos and no offspring, so GenIL is T-REX."""
    import genil.methods.genil as genil_method
    from genil.core.genetic import GeneticLog

    def breed(demos, config, rng):
        return demos, GeneticLog(0, np.zeros(config.n_ranks - 1, dtype=np.int64), 0, 0, 0)

    with mock.patch.object(genil_method, "breed", breed):
        yield


@contextlib.contextmanager
def wrong_parent_ranks() -> Iterator[None]:
    """Crossover copies each block's states from one parent and its per-step ranks from the other.

    Wraps ``genil.core.genetic.crossover_and_mutate``: every unmutated step whose pool index came from
    parent x takes y's rank at that step, and the other way round (a swapped ``np.where``).
    """
    import genil.core.genetic as genetic

    original = genetic.crossover_and_mutate

    def crossover(x, y, pool_size, config, rng):
        child = original(x, y, pool_size, config, rng)
        length = len(child["indices"])
        from_x = child["indices"] == x.indices[:length]
        swapped = np.where(from_x, y.ranks[:length], x.ranks[:length])
        child["ranks"] = np.where(child["mutated"], child["ranks"], swapped)
        return child

    with mock.patch.object(genetic, "crossover_and_mutate", crossover):
        yield


@contextlib.contextmanager
def no_mutation() -> Iterator[None]:
    """GenIL's mutation removed: crossover runs with ``p_mutation = 0`` (the random draws stay as they were)."""
    import genil.core.genetic as genetic

    original = genetic.crossover_and_mutate

    def crossover(x, y, pool_size, config, rng):
        return original(x, y, pool_size, dataclasses.replace(config, p_mutation=0.0), rng)

    with mock.patch.object(genetic, "crossover_and_mutate", crossover):
        yield


@contextlib.contextmanager
def inverted_noise_order() -> Iterator[None]:
    """D-REX ranks its rollouts the wrong way round: more noise ranks higher.

    Wraps the ``RankedSet.from_observations`` D-REX calls (``baselines.drex.RankedSet``) so that rank r of
    the noise levels becomes ``max - r``.
    """
    import baselines.drex as drex
    from genil.core.ranking import RankedSet

    class Inverted(RankedSet):
        @classmethod
        def from_observations(cls, observations, ranks, origins=None, terminated=None):
            top = max(ranks)
            return RankedSet.from_observations(observations, [top - r for r in ranks], origins, terminated)

    with mock.patch.object(drex, "RankedSet", Inverted):
        yield


@dataclass(frozen=True)
class Sabotage:
    """One way to break a method's defining step; ``methods`` are those it applies to (None: every reward method)."""

    make: Callable[[], contextlib.AbstractContextManager]
    methods: frozenset[str] | None
    what: str


SABOTAGES = {
    "flipped_labels": Sabotage(flipped_labels, None, "the T-REX loss reads every label inverted"),
    "shuffled_ranks": Sabotage(shuffled_ranks, None, "each ranked trajectory gets another one's rank"),
    "zero_learning_rate": Sabotage(zero_learning_rate, None, "the reward net never leaves its initialisation"),
    "no_offspring": Sabotage(no_offspring, frozenset({"genil"}), "GenIL without its GA: the two demos only (T-REX)"),
    "wrong_parent_ranks": Sabotage(wrong_parent_ranks, frozenset({"genil"}),
                                   "crossover takes each block's ranks from the other parent"),
    "no_mutation": Sabotage(no_mutation, frozenset({"genil"}), "crossover without mutation"),
    "inverted_noise_order": Sabotage(inverted_noise_order, frozenset({"drex"}), "D-REX ranks noisier rollouts higher"),
}


def sabotages_of(method: str) -> list[str]:
    """The sabotages that apply to ``method``, in :data:`SABOTAGES` order."""
    return [name for name, s in SABOTAGES.items() if s.methods is None or method in s.methods]
