"""Ranked trajectories, by index only.

A :class:`RankedSet` holds one ``pool`` of every visited state (state vectors
or Atari frame stacks) and any number of :class:`RankedTrajectory` objects,
each a sequence of row indices into the pool with a rank per step. The genetic
algorithm (``genil.core.genetic``) builds new trajectories by moving indices, so the
pool is never copied; reward learning samples snippet pairs from them
(:mod:`genil.core.snippets`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from genil.infra.errors import DataError


@dataclass(frozen=True, eq=False)
class RankedTrajectory:
    """One trajectory as pool rows with a per-step rank.

    ``indices``: (T,) int64 rows of :attr:`RankedSet.pool`; ``ranks``: (T,)
    float64 rank of each step (higher is better); ``origin``: a label such as
    ``"demo"``, ``"offspring"`` or ``"noise=0.5"``; ``terminated``: the
    episode ended in a terminal state (not at a time limit).
    """

    indices: np.ndarray
    ranks: np.ndarray
    origin: str
    terminated: bool = field(default=False, kw_only=True)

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
        terminated: Sequence[bool] | None = None,
    ) -> RankedSet:
        """Concatenate ``observations`` (each (T_k, *obs_shape)) into one pool.

        Trajectory k gets pool rows ``offset_k .. offset_k + T_k - 1`` and the
        constant per-step rank ``ranks[k]``; ``origins`` default to ``"demo"``,
        ``terminated`` (whether each episode ended in a terminal state) to False.
        All arrays must share ``obs_shape`` and dtype (mixing dtypes would
        silently up-cast, e.g. uint8 frames to float64, 8x the memory).
        """
        observations = [np.asarray(obs) for obs in observations]
        origins = ["demo"] * len(observations) if origins is None else list(origins)
        terminated = [False] * len(observations) if terminated is None else [bool(t) for t in terminated]
        if not observations:
            raise DataError("ranked set: no observation arrays given")
        if len({len(ranks), len(origins), len(terminated)} | {len(observations)}) != 1:
            raise DataError(
                f"ranked set: {len(observations)} observation arrays, {len(ranks)} ranks, "
                f"{len(origins)} origins and {len(terminated)} termination flags; give one of each per trajectory"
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
                terminated=terminated[k],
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
    def terminated(self) -> np.ndarray:
        """(M,) bool: each trajectory ended in a terminal state."""
        return np.array([t.terminated for t in self.trajectories], dtype=bool)

    def rank_cumsums(self, padding: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-trajectory rank cumsums with a leading 0, each trajectory followed by ``padding[k]`` steps of its last
        rank, end to end (sum (T_k + padding_k + 1),), and each one's offset (M,). ``padding``: (M,) int64 >= 0."""
        cumsums = [np.concatenate([[0.0], np.cumsum(np.concatenate([t.ranks, np.full(extra, t.ranks[-1])]))])
                   for t, extra in zip(self.trajectories, padding, strict=True)]
        offsets = np.concatenate([[0], np.cumsum(self.lengths + padding + 1)[:-1]]).astype(np.int64)
        return np.concatenate(cumsums), offsets
