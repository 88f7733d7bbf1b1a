"""GenIL's genetic algorithm: crossover, mutation and selection of ranked trajectories.

Every step of the bad demo carries rank 0 and every step of the good demo rank
``R``. One attempt of the GA:

1. **Parents.** Two distinct trajectories, uniform over the population (the
   demos plus the offspring accepted so far, so later generations breed from
   offspring).
2. **Crossover** (probability ``p_crossover``, else the attempt makes nothing).
   Draw a mixing weight ``w ~ U(0, 1)``; the offspring is as long as the
   shorter parent (both parents then cover every one of its time steps). Walk
   the time axis in blocks of length ``~ U{1, ..., crossover_step}``; each block
   copies pool indices and per-step ranks from parent x with probability ``w``,
   else from parent y, at the same time steps.
3. **Mutation.** Each block, with probability ``p_mutation``, is replaced by
   pool rows drawn uniformly from all visited states, and all its steps get one
   rank drawn uniformly from ``{0, ..., R}``.
4. **Selection.** The offspring is kept if its mean rank lies in an interval
   ``[k - h, k + h]`` (k = 1..R-1) whose quota is not yet full; the GA stops
   when ``n_offspring`` are kept, or fails after ``max_attempts``.

The GA moves pool indices, never observations, so it behaves identically on
state vectors and on Atari frame stacks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from genil.core.ranking import RankedSet, RankedTrajectory
from genil.infra.checks import bounded, check_fields
from genil.infra.errors import ConfigError, DataError


class GeneticSelectionError(ConfigError):
    """The GA could not fill every selection interval; ``log`` says how far it got."""

    def __init__(self, message: str, log: GeneticLog | None = None) -> None:
        super().__init__(message)
        self.log = log


@dataclass(frozen=True)
class GeneticConfig:
    """GA hyper-parameters (paper values as defaults); ``R = n_ranks``, ``K = n_offspring``."""

    n_offspring: int = bounded(12, ge=1)  # K, offspring kept (paper: 12)
    n_ranks: int = bounded(6, ge=2)  # R, rank levels between the bad (0) and good (R - 1) demo
    crossover_step: int = bounded(9, ge=1)  # longest crossover block, in steps (paper: < 10)
    p_crossover: float = bounded(0.9, ge=0, le=1)  # probability that a pair of parents is crossed
    p_mutation: float = bounded(0.05, ge=0, le=1)  # per-state probability of a mutation
    # h: an offspring whose mean rank lies in [k - h, k + h] fills interval k
    interval_halfwidth: float = bounded(0.25, gt=0, le=0.5, why="(so that the intervals [k - h, k + h] do not overlap)")
    max_attempts: int = bounded(20000, ge=1)  # offspring drawn before an unfilled interval is an error

    def __post_init__(self) -> None:
        check_fields(self, "genetic")

    def intervals(self) -> np.ndarray:
        """(R-1, 2) closed selection intervals ``[k - h, k + h]`` for k = 1..R-1, in rank units."""
        centres = np.arange(1, self.n_ranks, dtype=np.float64)
        return np.stack([centres - self.interval_halfwidth, centres + self.interval_halfwidth], axis=1)

    def quotas(self) -> np.ndarray:
        """(R-1,) int64 offspring per interval, summing to K, spread as evenly as possible."""
        edges = np.round(np.linspace(0, self.n_offspring, self.n_ranks)).astype(np.int64)
        return np.diff(edges)


@dataclass(frozen=True, eq=False)
class Offspring(RankedTrajectory):
    """A GA offspring: a :class:`RankedTrajectory` plus how it was made.

    ``block_lengths``: (n_blocks,) int64 crossover blocks in time order, summing
    to T (the last block is cut to fit); ``mutated``: (T,) bool steps replaced
    by mutation; ``parents``: indices into the trajectories of the population
    (demos first, then offspring in order of acceptance); ``weight``: the mixing
    weight w, the probability of each block coming from ``parents[0]``.
    """

    block_lengths: np.ndarray
    mutated: np.ndarray
    parents: tuple[int, int]
    weight: float

    def __post_init__(self) -> None:
        super().__post_init__()
        if int(self.block_lengths.sum()) != len(self) or self.mutated.shape != (len(self),):
            raise DataError(
                f"offspring: block lengths sum to {int(self.block_lengths.sum())} and the mutation mask "
                f"has shape {self.mutated.shape}, but the trajectory has {len(self)} steps"
            )


@dataclass(frozen=True, eq=False)
class GeneticLog:
    """What one :func:`breed` run did: attempts made and why offspring were rejected.

    ``accepted``: (R-1,) int64 offspring kept per selection interval.
    """

    attempts: int
    accepted: np.ndarray
    rejected_no_crossover: int
    rejected_outside_intervals: int
    rejected_quota_full: int


def initial_ranked_set(bad_obs: np.ndarray, good_obs: np.ndarray, config: GeneticConfig,
                       terminated: tuple[bool, bool] = (False, False)) -> RankedSet:
    """The two demos, (T_bad, *obs_shape) and (T_good, *obs_shape), with ranks 0 and R; ``terminated``: whether
    each (bad, good) ended in a terminal state."""
    return RankedSet.from_observations([bad_obs, good_obs], ranks=[0.0, float(config.n_ranks)], terminated=terminated)


def crossover_and_mutate(
    x: RankedTrajectory, y: RankedTrajectory, pool_size: int, config: GeneticConfig, rng: np.random.Generator
) -> dict[str, np.ndarray | float]:
    """Crossover of parents ``x`` and ``y`` followed by mutation (steps 2-3 above, crossover assumed to happen).

    ``pool_size``: number of pool rows N that mutation draws from. Returns the arrays of an :class:`Offspring`
    (``indices``, ``ranks``, ``block_lengths``, ``mutated``, each of the shorter parent's length but
    ``block_lengths``, one per block) and ``weight``, unvalidated, so that rejected children cost no validation.
    """
    length = min(len(x), len(y))
    weight = float(rng.random())
    # At most `length` blocks are needed since each is >= 1 step; cut the walk at `length`.
    block_lengths = rng.integers(1, config.crossover_step, size=length, endpoint=True)
    ends = np.cumsum(block_lengths)
    n_blocks = int(np.searchsorted(ends, length)) + 1
    block_lengths = block_lengths[:n_blocks]
    block_lengths[-1] -= ends[n_blocks - 1] - length

    from_x = np.repeat(rng.random(n_blocks) < weight, block_lengths)
    indices = np.where(from_x, x.indices[:length], y.indices[:length])
    ranks = np.where(from_x, x.ranks[:length], y.ranks[:length])

    mutated_blocks = rng.random(n_blocks) < config.p_mutation
    mutated = np.repeat(mutated_blocks, block_lengths)
    n_mutated = int(mutated.sum())
    if n_mutated:
        indices[mutated] = rng.integers(0, pool_size, size=n_mutated)
        block_ranks = rng.integers(0, config.n_ranks, size=int(mutated_blocks.sum()), endpoint=True)
        ranks[mutated] = np.repeat(block_ranks, block_lengths[mutated_blocks])
    return {"indices": indices, "ranks": ranks, "block_lengths": block_lengths, "mutated": mutated, "weight": weight}


def breed(demos: RankedSet, config: GeneticConfig, rng: np.random.Generator) -> tuple[RankedSet, GeneticLog]:
    """Run the GA until ``config.n_offspring`` offspring pass selection.

    ``demos``: the initial population (at least two trajectories, usually from
    :func:`initial_ranked_set`). Returns the same pool with the demos followed
    by the accepted offspring, and a :class:`GeneticLog`. Raises
    :class:`GeneticSelectionError` if ``max_attempts`` run out first.
    """
    if len(demos.trajectories) < 2:
        raise DataError(f"genetic: breeding needs at least 2 trajectories, got {len(demos.trajectories)}")
    intervals, quotas = config.intervals(), config.quotas()
    accepted = np.zeros(len(quotas), dtype=np.int64)
    population: list[RankedTrajectory] = list(demos.trajectories)
    rejected = {"no_crossover": 0, "outside_intervals": 0, "quota_full": 0}
    if config.p_crossover == 0:
        raise GeneticSelectionError(
            "genetic.p_crossover is 0, so no offspring can ever be made; set genetic.p_crossover > 0 (paper: 0.9)",
            _log(0, accepted, rejected),
        )
    attempts = 0
    while accepted.sum() < config.n_offspring and attempts < config.max_attempts:
        attempts += 1
        first = int(rng.integers(len(population)))
        second = int(rng.integers(len(population) - 1))
        second += second >= first
        if rng.random() >= config.p_crossover:
            rejected["no_crossover"] += 1
            continue
        child = crossover_and_mutate(population[first], population[second], len(demos.pool), config, rng)
        mean = child["ranks"].mean()
        inside = (intervals[:, 0] <= mean) & (mean <= intervals[:, 1])
        open_slots = np.flatnonzero(inside & (accepted < quotas))
        if len(open_slots):
            accepted[open_slots[0]] += 1
            population.append(Offspring(origin="offspring", parents=(first, second),
                                        terminated=_ends_in_termination(population[first], population[second]),
                                        **child))
        else:
            rejected["quota_full" if inside.any() else "outside_intervals"] += 1
    log = _log(attempts, accepted, rejected)
    if accepted.sum() < config.n_offspring:
        unfilled = [
            f"[{lo:g}, {hi:g}] ({n}/{q})" for (lo, hi), n, q in zip(intervals, accepted, quotas, strict=True) if n < q
        ]
        raise GeneticSelectionError(
            f"genetic selection accepted {int(accepted.sum())} of {config.n_offspring} offspring in "
            f"{attempts} attempts; unfilled intervals (accepted/quota): {', '.join(unfilled)}; "
            f"rejected {rejected['outside_intervals']} outside every interval, {rejected['quota_full']} "
            f"in full intervals, {rejected['no_crossover']} without crossover. Raise genetic.max_attempts, "
            "widen genetic.interval_halfwidth, or lower genetic.n_offspring",
            log,
        )
    return demos.with_trajectories(population[len(demos.trajectories) :]), log


def _ends_in_termination(x: RankedTrajectory, y: RankedTrajectory) -> bool:
    """An offspring is as long as its shorter parent, so it ends where that parent ended: in a terminal state if
    a parent of its length terminated."""
    length = min(len(x), len(y))
    return any(parent.terminated for parent in (x, y) if len(parent) == length)


def _log(attempts: int, accepted: np.ndarray, rejected: dict[str, int]) -> GeneticLog:
    return GeneticLog(
        attempts=attempts,
        accepted=accepted.copy(),
        rejected_no_crossover=rejected["no_crossover"],
        rejected_outside_intervals=rejected["outside_intervals"],
        rejected_quota_full=rejected["quota_full"],
    )
