"""T-REX-style snippet pairs of a :class:`~genil.core.ranking.RankedSet`, by index only.

Reward learning compares snippet pairs (Brown et al., 2019): two trajectories,
one snippet of equal length from each, labelled by which snippet has the
higher summed per-step rank; pairs of equal sum are dropped. With the T-REX
Atari "progress constraint" the snippet of the better trajectory (higher mean
rank) starts no earlier than that of the worse one. :class:`SnippetPairs`
stores only (trajectory, start, length, label); observations are gathered from
the pool per minibatch through :meth:`SnippetPairs.flat_indices`.

**What happens after a trajectory terminates** (``snippets.termination``).
Both snippets of a pair have one length, so with ``cut`` (the paper's and
T-REX's set-up: every snippet lies inside its trajectory) adding a constant to
every per-step reward moves both predicted returns equally and the loss not at
all: the preferences never fix the reward's per-step level, and on a task that
terminates (Hopper falls) PPO reads that level as an alive bonus of arbitrary
sign and size. With ``absorbing`` a trajectory that terminated (fell; not one
cut by a time limit) continues for ``max_length - 1`` steps in an absorbing
state of reward 0, carrying its last step's rank, and a snippet may run into
it: a pair whose snippets hold different numbers of real steps then compares
``L_a * c`` with ``L_b * c``, so the level is learned from the ranking (the bad
demo's early end below staying up). A learned absorbing reward would add
nothing: the loss is unchanged by shifting it and every state's reward
together, so it can be pinned at 0, which is also the value PPO bootstraps
after a termination. Pairs whose snippets are both wholly absorbing are
dropped (both returns are 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from genil.core.ranking import RankedSet
from genil.infra.checks import bounded, check_fields
from genil.infra.errors import ConfigError, DataError, require

MIN_PAIRS = 10


@dataclass(frozen=True)
class SnippetConfig:
    """How many snippet pairs to sample, how long (in steps) a snippet is, and what follows a termination.

    ``termination``: ``cut`` (snippets lie inside their trajectory; the paper's set-up) or ``absorbing`` (a
    terminated trajectory continues in an absorbing state of reward 0; see the module docstring).
    """

    n_pairs: int = bounded(5000, ge=MIN_PAIRS, why="(so that pairs are left for training and for the held-out accuracy)")  # pairs sampled
    min_length: int = bounded(100, ge=1)  # shortest snippet, in steps
    max_length: int = bounded(300, ge=1)  # longest snippet, in steps
    progress_constraint: bool = False  # T-REX's Atari rule: the better snippet starts no earlier
    termination: Literal["cut", "absorbing"] = "cut"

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
    ``label``: (P,) int64, 1 if snippet 1 has the higher summed rank, else 0;
    ``absorbing``: a snippet of a terminated trajectory may run past its end,
    into absorbing steps of reward 0 (``snippets.termination = "absorbing"``).
    """

    trajectory: np.ndarray
    start: np.ndarray
    length: np.ndarray
    label: np.ndarray
    absorbing: bool = False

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
        object.__setattr__(self, "absorbing", bool(self.absorbing))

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
        if self.absorbing:
            overrun &= ~ranked.terminated[self.trajectory]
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
        return SnippetPairs(self.trajectory[which], self.start[which], self.length[which], self.label[which],
                            self.absorbing)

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

    def real_steps(self, ranked: RankedSet, which: slice | np.ndarray) -> np.ndarray:
        """(B, 2) int64 steps of each snippet of pairs ``which`` that lie inside its trajectory (the rest are
        absorbing); the pairs' lengths unless :attr:`absorbing`."""
        length = np.repeat(self.length[which][:, None], 2, axis=1)
        if not self.absorbing:
            return length
        return np.clip(ranked.lengths[self.trajectory[which]] - self.start[which], 0, length)

    def flat_indices(self, ranked: RankedSet, which: slice | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pool rows of every real (not absorbing) state of the B pairs selected by ``which``.

        Returns ``pool_indices`` (S,) int64 and ``segment_ids`` (S,) int64 in
        ``0 .. 2B - 1``: pair b's snippet 0 is segment 2b, snippet 1 is 2b + 1,
        S = the pairs' summed :meth:`real_steps`. A snippet's predicted return is
        the segment sum of the reward over ``ranked.gather(pool_indices)``
        (absorbing steps add 0).
        """
        stacked, offsets = ranked._stacked_indices
        length = self.real_steps(ranked, which).reshape(-1)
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
    summed ranks tie are dropped; at most ``20 * n_pairs`` are drawn. With
    ``termination = "absorbing"`` a terminated trajectory counts ``max_length -
    1`` absorbing steps more (of its last step's rank), and candidates whose two
    snippets are both wholly absorbing are dropped too.
    """
    absorbing = config.termination == "absorbing"
    padding = np.where(ranked.terminated, config.max_length - 1, 0).astype(np.int64) if absorbing \
        else np.zeros(len(ranked.trajectories), dtype=np.int64)
    lengths = ranked.lengths + padding
    usable = np.flatnonzero(lengths >= config.min_length)
    if len(usable) < 2:
        longest = np.sort(lengths)[::-1]
        second = int(longest[1]) if len(longest) > 1 else 0
        raise ConfigError(
            f"snippets.min_length {config.min_length} is longer than all but {len(usable)} of the "
            f"{len(lengths)} trajectories (longest {int(longest[0]) if len(longest) else 0} steps, "
            f"second longest {second}); pairs need two trajectories, so lower snippets.min_length to at most {second}"
        )
    cumsums, cum_offsets = ranked.rank_cumsums(padding)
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
        if absorbing:
            decided &= (start < ranked.lengths[trajectory]).any(axis=1)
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
    return SnippetPairs(trajectory=trajectory, start=start, length=length, label=label, absorbing=absorbing)
