"""Ranked trajectories and T-REX-style snippet pairs, by index only.

A :class:`RankedSet` holds one ``pool`` of every visited state (state vectors
or Atari frame stacks) and any number of :class:`RankedTrajectory` objects,
each a sequence of row indices into the pool with a rank per step. The genetic
algorithm (``genil.core.genetic``) builds new trajectories by moving indices, so the
pool is never copied.

Reward learning compares snippet pairs (Brown et al., 2019): two trajectories,
one snippet of equal length from each, labelled by which snippet has the
higher summed per-step rank; pairs of equal sum are dropped. With the T-REX
Atari "progress constraint" the snippet of the better trajectory (higher mean
rank) starts no earlier than that of the worse one. :class:`SnippetPairs`
stores only (trajectory, start, length, label); observations are gathered from
the pool per minibatch through :meth:`SnippetPairs.flat_indices`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from genil.infra.checks import bounded, check_fields
from genil.infra.errors import ConfigError, DataError, require


@dataclass(frozen=True, eq=False)
class RankedTrajectory:
    """One trajectory as pool rows with a per-step rank.

    ``indices``: (T,) int64 rows of :attr:`RankedSet.pool`; ``ranks``: (T,)
    float64 rank of each step (higher is better); ``origin``: a label such as
    ``"demo"``, ``"offspring"`` or ``"noise=0.5"``.
    """

    indices: np.ndarray
    ranks: np.ndarray
    origin: str

    def __post_init__(self) -> None:
        indices = np.asarray(self.indices)
        ranks = np.asarray(self.ranks)
        if indices.ndim != 1 or ranks.ndim != 1:
            raise DataError(
                f"{self.origin} trajectory: indices and ranks must be 1-D, got shapes {indices.shape} and {ranks.shape}"
            )
        if len(indices) != len(ranks):
            raise DataError(f"{self.origin} trajectory: {len(indices)} indices but {len(ranks)} ranks")
        if len(indices) == 0:
            raise DataError(f"{self.origin} trajectory is empty; it needs at least one step")
        if not np.issubdtype(indices.dtype, np.integer):
            raise DataError(f"{self.origin} trajectory: indices must be integers, got {indices.dtype}")
        ranks = ranks.astype(np.float64, copy=False)
        if not np.isfinite(ranks).all():
            raise DataError(f"{self.origin} trajectory: ranks contain NaN or inf")
        object.__setattr__(self, "indices", indices.astype(np.int64, copy=False))
        object.__setattr__(self, "ranks", ranks)

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def mean_rank(self) -> float:
        """Mean per-step rank: the trajectory's strength."""
        return float(self.ranks.mean())


@dataclass(frozen=True, eq=False)
class RankedSet:
    """A pool of states and the ranked trajectories that index into it.

    ``pool``: (N, *obs_shape) every visited state, any dtype;
    ``trajectories``: each indexes rows of ``pool``.
    """

    pool: np.ndarray
    trajectories: tuple[RankedTrajectory, ...]

    def __post_init__(self) -> None:
        if not isinstance(self.pool, np.ndarray) or self.pool.ndim < 1:
            raise DataError("ranked set: pool must be a numpy array of shape (N, *obs_shape)")
        object.__setattr__(self, "trajectories", tuple(self.trajectories))
        n = len(self.pool)
        for k, trajectory in enumerate(self.trajectories):
            if not isinstance(trajectory, RankedTrajectory):
                raise DataError(f"ranked set: trajectory {k} is a {type(trajectory).__name__}, not a RankedTrajectory")
            lo, hi = int(trajectory.indices.min()), int(trajectory.indices.max())
            if lo < 0 or hi >= n:
                raise DataError(
                    f"ranked set: trajectory {k} ({trajectory.origin}) indexes pool rows "
                    f"[{lo}, {hi}] but the pool has {n} rows"
                )

    @classmethod
    def from_observations(
        cls,
        observations: Sequence[np.ndarray],
        ranks: Sequence[float],
        origins: Sequence[str] | None = None,
    ) -> RankedSet:
        """Concatenate ``observations`` (each (T_k, *obs_shape)) into one pool.

        Trajectory k gets pool rows ``offset_k .. offset_k + T_k - 1`` and the
        constant per-step rank ``ranks[k]``; ``origins`` default to ``"demo"``.
        All arrays must share ``obs_shape`` and dtype (mixing dtypes would
        silently up-cast, e.g. uint8 frames to float64, 8x the memory).
        """
        observations = [np.asarray(obs) for obs in observations]
        origins = ["demo"] * len(observations) if origins is None else list(origins)
        if not observations:
            raise DataError("ranked set: no observation arrays given")
        if len(ranks) != len(observations) or len(origins) != len(observations):
            raise DataError(
                f"ranked set: {len(observations)} observation arrays, {len(ranks)} ranks "
                f"and {len(origins)} origins; give one of each per trajectory"
            )
        first = observations[0]
        for k, obs in enumerate(observations):
            if obs.ndim < 1 or len(obs) == 0:
                raise DataError(f"ranked set: trajectory {k} ({origins[k]}) has no steps")
            if obs.shape[1:] != first.shape[1:] or obs.dtype != first.dtype:
                raise DataError(
                    f"ranked set: trajectory {k} ({origins[k]}) has observations of shape "
                    f"{obs.shape[1:]} and dtype {obs.dtype}, but trajectory 0 has "
                    f"{first.shape[1:]} and {first.dtype}; all trajectories must come from one task"
                )
        lengths = [len(obs) for obs in observations]
        offsets = np.concatenate([[0], np.cumsum(lengths)])
        trajectories = tuple(
            RankedTrajectory(
                indices=np.arange(offsets[k], offsets[k + 1], dtype=np.int64),
                ranks=np.full(lengths[k], float(ranks[k])),
                origin=str(origins[k]),
            )
            for k in range(len(observations))
        )
        return cls(pool=np.concatenate(observations, axis=0), trajectories=trajectories)

    def with_trajectories(self, extra: Sequence[RankedTrajectory]) -> RankedSet:
        """The same pool with ``extra`` trajectories appended."""
        return RankedSet(pool=self.pool, trajectories=self.trajectories + tuple(extra))

    def gather(self, indices: np.ndarray) -> np.ndarray:
        """Pool rows ``indices`` (S,) -> observations (S, *obs_shape)."""
        return self.pool[indices]

    @cached_property
    def lengths(self) -> np.ndarray:
        """(M,) int64 number of steps of each trajectory."""
        return np.array([len(t) for t in self.trajectories], dtype=np.int64)

    @cached_property
    def mean_ranks(self) -> np.ndarray:
        """(M,) float64 mean per-step rank of each trajectory."""
        return np.array([t.mean_rank for t in self.trajectories], dtype=np.float64)

    @cached_property
    def _stacked_indices(self) -> tuple[np.ndarray, np.ndarray]:
        """All trajectories' pool rows end to end (sum T_k,) and each one's offset (M,)."""
        offsets = np.concatenate([[0], np.cumsum(self.lengths)[:-1]]).astype(np.int64)
        return np.concatenate([t.indices for t in self.trajectories]), offsets

    @cached_property
    def _stacked_rank_cumsums(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-trajectory rank cumsums with a leading 0, end to end (sum (T_k + 1),), and offsets (M,)."""
        cumsums = [np.concatenate([[0.0], np.cumsum(t.ranks)]) for t in self.trajectories]
        offsets = np.concatenate([[0], np.cumsum(self.lengths + 1)[:-1]]).astype(np.int64)
        return np.concatenate(cumsums), offsets


MIN_PAIRS = 10


@dataclass(frozen=True)
class SnippetConfig:
    """How many snippet pairs to sample and how long (in steps) a snippet is."""

    n_pairs: int = bounded(5000, ge=MIN_PAIRS, why="(so that pairs are left for training and for the held-out accuracy)")
    min_length: int = bounded(100, ge=1)
    max_length: int = bounded(300, ge=1)
    progress_constraint: bool = False

    def __post_init__(self) -> None:
        check_fields(self, "snippets")
        require(
            self.max_length >= self.min_length,
            "snippets.max_length",
            f"must be an integer >= snippets.min_length ({self.min_length}), got {self.max_length!r}",
        )


@dataclass(frozen=True, eq=False)
class SnippetPairs:
    """P snippet pairs as indices into a :class:`RankedSet`.

    ``trajectory``: (P, 2) int64 index into ``RankedSet.trajectories``;
    ``start``: (P, 2) int64 first step of each snippet within its trajectory;
    ``length``: (P,) int64 steps, shared by both snippets of a pair;
    ``label``: (P,) int64, 1 if snippet 1 has the higher summed rank, else 0.
    """

    trajectory: np.ndarray
    start: np.ndarray
    length: np.ndarray
    label: np.ndarray

    def __post_init__(self) -> None:
        fields = {
            name: np.asarray(getattr(self, name), dtype=np.int64) for name in ("trajectory", "start", "length", "label")
        }
        p = len(fields["length"])
        if fields["trajectory"].shape != (p, 2) or fields["start"].shape != (p, 2) or fields["label"].shape != (p,):
            raise DataError(
                "snippet pairs: expected trajectory and start of shape (P, 2), length and label of shape (P,), got "
                + ", ".join(f"{name} {value.shape}" for name, value in fields.items())
            )
        if p and (
            fields["length"].min() < 1
            or fields["start"].min() < 0
            or fields["trajectory"].min() < 0
            or not np.isin(fields["label"], (0, 1)).all()
        ):
            raise DataError("snippet pairs: lengths must be >= 1, starts and trajectories >= 0 and labels 0 or 1")
        for name, value in fields.items():
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return len(self.length)

    def check_fits(self, ranked: RankedSet) -> None:
        """DataError unless every snippet lies inside its trajectory of ``ranked``."""
        n_trajectories = len(ranked.trajectories)
        if len(self) and int(self.trajectory.max()) >= n_trajectories:
            raise DataError(
                f"snippet pairs index trajectory {int(self.trajectory.max())} but the ranked set has "
                f"{n_trajectories}; sample the pairs from the ranked set they are trained on"
            )
        overrun = self.start + self.length[:, None] > ranked.lengths[self.trajectory]
        if overrun.any():
            pair, side = (int(i) for i in np.argwhere(overrun)[0])
            raise DataError(
                f"snippet pair {pair}: snippet {side} (steps {int(self.start[pair, side])} to "
                f"{int(self.start[pair, side] + self.length[pair]) - 1}) runs past the end of trajectory "
                f"{int(self.trajectory[pair, side])} ({int(ranked.lengths[self.trajectory[pair, side]])} steps); "
                "sample the pairs from the ranked set they are trained on"
            )

    def take(self, which: slice | np.ndarray) -> SnippetPairs:
        """The pairs selected by ``which`` (a slice or (B,) int array)."""
        return SnippetPairs(self.trajectory[which], self.start[which], self.length[which], self.label[which])

    def split(self, fraction: float, rng: np.random.Generator) -> tuple[SnippetPairs, SnippetPairs]:
        """Shuffle into disjoint (train, held_out); ``fraction`` of the pairs is held out.

        ``fraction`` in [0, 1). At least one pair is kept for training and,
        when ``fraction > 0`` and there are two or more pairs, one held out.
        """
        require(0.0 <= fraction < 1.0, "fraction", f"must be in [0, 1), got {fraction!r}")
        n_held = int(round(fraction * len(self)))
        if fraction > 0:
            n_held = min(max(n_held, 1), len(self) - 1)
        order = rng.permutation(len(self))
        return self.take(np.sort(order[n_held:])), self.take(np.sort(order[:n_held]))

    def flat_indices(self, ranked: RankedSet, which: slice | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pool rows of every state of the B pairs selected by ``which``.

        Returns ``pool_indices`` (S,) int64 and ``segment_ids`` (S,) int64 in
        ``0 .. 2B - 1``: pair b's snippet 0 is segment 2b, snippet 1 is 2b + 1,
        S = 2 * sum of the pairs' lengths. A snippet's predicted return is the
        segment sum of the reward over ``ranked.gather(pool_indices)``.
        """
        stacked, offsets = ranked._stacked_indices
        length = np.repeat(self.length[which], 2)
        # Position in `stacked` = segment base + position in the flat output.
        base = (
            offsets[self.trajectory[which].reshape(-1)] + self.start[which].reshape(-1) - (np.cumsum(length) - length)
        )
        flat = np.repeat(base, length) + np.arange(int(length.sum()), dtype=np.int64)
        return stacked[flat], np.repeat(np.arange(len(length), dtype=np.int64), length)


def sample_snippet_pairs(ranked: RankedSet, config: SnippetConfig, rng: np.random.Generator) -> SnippetPairs:
    """Sample ``config.n_pairs`` labelled snippet pairs from ``ranked``.

    Per candidate: two distinct trajectories (uniform among those with at least
    ``min_length`` steps), a length uniform in ``[min_length, min(max_length,
    T_a, T_b)]``, starts uniform over the valid range. With the progress
    constraint the worse trajectory's start is drawn from ``[0, min(T_a, T_b) -
    L]`` and the better one's from ``[start_worse, T_better - L]`` (as in
    T-REX's Atari code, so a candidate is never infeasible; equal mean ranks
    count snippet 0 as the better). Candidates whose
    summed ranks tie are dropped; at most ``20 * n_pairs`` are drawn.
    """
    lengths = ranked.lengths
    usable = np.flatnonzero(lengths >= config.min_length)
    if len(usable) < 2:
        longest = np.sort(lengths)[::-1]
        second = int(longest[1]) if len(longest) > 1 else 0
        raise ConfigError(
            f"snippets.min_length {config.min_length} is longer than all but {len(usable)} of the "
            f"{len(lengths)} trajectories (longest {int(longest[0]) if len(longest) else 0} steps, "
            f"second longest {second}); pairs need two trajectories, so lower snippets.min_length to at most {second}"
        )
    cumsums, cum_offsets = ranked._stacked_rank_cumsums
    # Sums are differences of cumulative sums, so equal fractional ranks (e.g. 0.1) can differ by rounding.
    tie_tolerance = 1e-9 * max(1.0, float(np.abs(cumsums).max()))
    budget = 20 * config.n_pairs
    drawn = 0
    kept: list[tuple[np.ndarray, ...]] = []
    n_kept = 0
    while n_kept < config.n_pairs and drawn < budget:
        m = min(budget - drawn, max(256, 2 * (config.n_pairs - n_kept)))
        drawn += m
        first = rng.integers(len(usable), size=m)
        second = rng.integers(len(usable) - 1, size=m)
        second += second >= first
        trajectory = usable[np.stack([first, second], axis=1)]
        t_len = lengths[trajectory]
        length = rng.integers(config.min_length, np.minimum(config.max_length, t_len.min(axis=1)) + 1)
        if config.progress_constraint:
            better = (ranked.mean_ranks[trajectory[:, 1]] > ranked.mean_ranks[trajectory[:, 0]]).astype(np.int64)
            rows = np.arange(m)
            worse_start = rng.integers(0, t_len.min(axis=1) - length + 1)
            better_start = rng.integers(worse_start, t_len[rows, better] - length + 1)
            start = np.empty((m, 2), dtype=np.int64)
            start[rows, better] = better_start
            start[rows, 1 - better] = worse_start
        else:
            start = rng.integers(0, t_len - length[:, None] + 1)
        base = cum_offsets[trajectory] + start
        sums = cumsums[base + length[:, None]] - cumsums[base]
        decided = np.abs(sums[:, 1] - sums[:, 0]) > tie_tolerance
        label = (sums[:, 1] > sums[:, 0]).astype(np.int64)
        kept.append((trajectory[decided], start[decided], length[decided], label[decided]))
        n_kept += int(decided.sum())
    if n_kept < config.n_pairs:
        raise ConfigError(
            f"snippets.n_pairs {config.n_pairs}: only {n_kept} of {drawn} sampled snippet pairs had "
            f"unequal summed ranks (distinct trajectory mean ranks: {np.unique(ranked.mean_ranks[usable]).tolist()}); "
            "give the trajectories different ranks (e.g. run the genetic step) or lower snippets.n_pairs"
        )
    trajectory, start, length, label = (np.concatenate(parts)[: config.n_pairs] for parts in zip(*kept, strict=True))
    return SnippetPairs(trajectory=trajectory, start=start, length=length, label=label)
