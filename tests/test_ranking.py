"""Ranked sets and snippet pairs: validation, valid ranges, labels, progress constraint, batching."""

from __future__ import annotations

import numpy as np
import pytest

from genil.core.ranking import RankedSet, RankedTrajectory
from genil.core.snippets import SnippetConfig, SnippetPairs, sample_snippet_pairs
from genil.infra.errors import ConfigError, DataError


def _varied_set(lengths=(400, 350, 500, 120, 60), seed=0) -> RankedSet:
    """Trajectories with per-step ranks that vary along time, like GA offspring (the last one is short)."""
    rng = np.random.default_rng(seed)
    base = RankedSet.from_observations([rng.normal(size=(n, 5)) for n in lengths], ranks=[0.0] * len(lengths))
    varied = tuple(
        RankedTrajectory(t.indices, rng.integers(0, 7, size=len(t)).astype(float), f"varied {k}")
        for k, t in enumerate(base.trajectories)
    )
    return RankedSet(pool=base.pool, trajectories=varied)


def _summed_rank(ranked: RankedSet, trajectory: int, start: int, length: int) -> float:
    return float(ranked.trajectories[trajectory].ranks[start : start + length].sum())


def test_from_observations_builds_one_pool_and_constant_ranks():
    a, b = np.zeros((3, 2), np.float32), np.ones((4, 2), np.float32)
    ranked = RankedSet.from_observations([a, b], ranks=[0, 6], origins=["demo", "noise=0.5"])
    assert ranked.pool.shape == (7, 2)
    np.testing.assert_array_equal(ranked.trajectories[1].indices, [3, 4, 5, 6])
    np.testing.assert_array_equal(ranked.trajectories[1].ranks, [6.0] * 4)
    assert ranked.trajectories[1].origin == "noise=0.5" and ranked.trajectories[0].indices.dtype == np.int64
    np.testing.assert_array_equal(ranked.gather(ranked.trajectories[1].indices), b)
    np.testing.assert_array_equal(ranked.lengths, [3, 4])
    np.testing.assert_array_equal(ranked.mean_ranks, [0.0, 6.0])
    assert len(ranked.trajectories[0]) == 3 and ranked.trajectories[1].mean_rank == 6.0


def test_with_trajectories_shares_the_pool():
    ranked = RankedSet.from_observations([np.zeros((5, 2))], ranks=[1.0])
    extra = RankedTrajectory(np.array([4, 0, 2]), np.array([1.0, 2.0, 3.0]), "offspring")
    bigger = ranked.with_trajectories([extra])
    assert bigger.pool is ranked.pool and len(bigger.trajectories) == 2 and bigger.trajectories[1] is extra


@pytest.mark.parametrize(
    "indices, ranks, message",
    [
        (np.zeros((2, 2), int), np.zeros(4), "1-D"),
        (np.arange(3), np.zeros(2), "3 indices but 2 ranks"),
        (np.arange(0), np.zeros(0), "empty"),
        (np.arange(3.0), np.zeros(3), "integers"),
        (np.arange(3), np.array([0.0, np.nan, 1.0]), "NaN"),
    ],
)
def test_ranked_trajectory_validation(indices, ranks, message):
    with pytest.raises(DataError, match=message):
        RankedTrajectory(indices, ranks, "demo")


def test_out_of_range_indices_name_the_trajectory():
    pool = np.zeros((5, 2))
    good = RankedTrajectory(np.arange(5), np.zeros(5), "demo")
    bad = RankedTrajectory(np.array([0, 5]), np.zeros(2), "offspring")
    with pytest.raises(DataError, match=r"trajectory 1 \(offspring\).*\[0, 5\].*5 rows"):
        RankedSet(pool=pool, trajectories=(good, bad))


def test_mismatched_observation_shapes_or_dtypes_raise():
    with pytest.raises(DataError, match=r"trajectory 1 .*shape \(3,\)"):
        RankedSet.from_observations([np.zeros((4, 2)), np.zeros((4, 3))], ranks=[0, 1])
    with pytest.raises(DataError, match="trajectory 1 .*dtype float64"):
        RankedSet.from_observations([np.zeros((4, 84, 84, 4), np.uint8), np.zeros((4, 84, 84, 4))], ranks=[0, 1])
    with pytest.raises(DataError, match="2 observation arrays, 1 ranks"):
        RankedSet.from_observations([np.zeros((4, 2)), np.zeros((4, 2))], ranks=[0])


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"n_pairs": 0}, "snippets.n_pairs"),
        ({"min_length": 0}, "snippets.min_length"),
        ({"min_length": 10.5}, "snippets.min_length"),
        ({"min_length": 50, "max_length": 40}, "snippets.max_length"),
        ({"progress_constraint": 1}, "snippets.progress_constraint"),
    ],
)
def test_invalid_snippet_config_names_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=f"{field} "):
        SnippetConfig(**kwargs)


@pytest.mark.parametrize("progress_constraint", [False, True])
def test_pairs_are_valid_labelled_and_never_tied(progress_constraint):
    ranked = _varied_set()
    config = SnippetConfig(n_pairs=2000, min_length=100, max_length=300, progress_constraint=progress_constraint)
    pairs = sample_snippet_pairs(ranked, config, np.random.default_rng(0))
    assert len(pairs) == 2000
    assert (pairs.trajectory[:, 0] != pairs.trajectory[:, 1]).all()
    assert not np.isin(pairs.trajectory, [4]).any(), "the 60-step trajectory is shorter than min_length"
    assert (pairs.length >= 100).all() and (pairs.length <= 300).all()
    lengths = ranked.lengths[pairs.trajectory]
    assert (pairs.start >= 0).all() and (pairs.start + pairs.length[:, None] <= lengths).all()
    assert (pairs.length <= lengths.min(axis=1)).all()
    for p in range(len(pairs)):
        sums = [_summed_rank(ranked, pairs.trajectory[p, i], pairs.start[p, i], pairs.length[p]) for i in (0, 1)]
        assert sums[0] != sums[1]
        assert pairs.label[p] == int(sums[1] > sums[0])
    assert 0.35 < pairs.label.mean() < 0.65


def test_progress_constraint_starts_the_better_snippet_no_earlier():
    rng = np.random.default_rng(1)
    ranked = RankedSet.from_observations([rng.normal(size=(n, 3)) for n in (300, 500, 400)], ranks=[0.0, 2.0, 5.0])
    config = SnippetConfig(n_pairs=1000, min_length=50, max_length=100, progress_constraint=True)
    pairs = sample_snippet_pairs(ranked, config, np.random.default_rng(2))
    better = np.argmax(ranked.mean_ranks[pairs.trajectory], axis=1)
    rows = np.arange(len(pairs))
    assert (pairs.start[rows, better] >= pairs.start[rows, 1 - better]).all()
    # Constant ranks per trajectory: the label is always the better trajectory.
    np.testing.assert_array_equal(pairs.label, better)
    unconstrained = sample_snippet_pairs(ranked, SnippetConfig(1000, 50, 100), np.random.default_rng(2))
    better = np.argmax(ranked.mean_ranks[unconstrained.trajectory], axis=1)
    assert (unconstrained.start[rows, better] < unconstrained.start[rows, 1 - better]).any()


def test_same_seed_same_pairs():
    ranked, config = _varied_set(), SnippetConfig(n_pairs=300)
    a = sample_snippet_pairs(ranked, config, np.random.default_rng(9))
    b = sample_snippet_pairs(ranked, config, np.random.default_rng(9))
    for name in ("trajectory", "start", "length", "label"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


@pytest.mark.parametrize("rank", [3.0, 0.1])
def test_equal_rank_set_raises(rank):
    """Fractional constant ranks must tie exactly too, despite rounding in cumulative sums."""
    ranked = RankedSet.from_observations([np.zeros((1000, 2)), np.zeros((800, 2))], ranks=[rank, rank])
    with pytest.raises(ConfigError, match=r"snippets.n_pairs 50: only 0 of 1000 .*different ranks"):
        sample_snippet_pairs(ranked, SnippetConfig(n_pairs=50, min_length=10, max_length=20), np.random.default_rng(0))


def test_close_fractional_ranks_are_not_ties():
    ranked = RankedSet.from_observations([np.zeros((1000, 2)), np.zeros((800, 2))], ranks=[0.1, 0.1001])
    pairs = sample_snippet_pairs(
        ranked, SnippetConfig(n_pairs=50, min_length=10, max_length=20), np.random.default_rng(0)
    )
    np.testing.assert_array_equal(pairs.label, (pairs.trajectory[:, 1] == 1).astype(np.int64))


def test_min_length_longer_than_trajectories_raises_naming_the_field():
    ranked = RankedSet.from_observations([np.zeros((90, 2)), np.zeros((40, 2)), np.zeros((30, 2))], ranks=[0, 1, 2])
    with pytest.raises(ConfigError, match=r"snippets.min_length 100 .*longest 90 .*at most 40"):
        sample_snippet_pairs(ranked, SnippetConfig(min_length=100, max_length=200), np.random.default_rng(0))


def test_flat_indices_match_a_loop_over_snippets():
    ranked = _varied_set()
    # Trajectories that are not contiguous pool ranges, as GA offspring are.
    rng = np.random.default_rng(3)
    shuffled = RankedTrajectory(
        rng.permutation(len(ranked.pool))[:450], rng.integers(0, 7, 450).astype(float), "offspring"
    )
    ranked = ranked.with_trajectories([shuffled])
    pairs = sample_snippet_pairs(ranked, SnippetConfig(n_pairs=200, min_length=20, max_length=60), rng)
    which = np.array([5, 0, 17, 199])
    pool_indices, segment_ids = pairs.flat_indices(ranked, which)
    expected_rows, expected_segments = [], []
    for b, p in enumerate(which):
        for i in (0, 1):
            t, s, n = pairs.trajectory[p, i], pairs.start[p, i], pairs.length[p]
            expected_rows.extend(ranked.trajectories[t].indices[s : s + n])
            expected_segments.extend([2 * b + i] * n)
    np.testing.assert_array_equal(pool_indices, expected_rows)
    np.testing.assert_array_equal(segment_ids, expected_segments)
    sliced, _ = pairs.flat_indices(ranked, slice(0, 3))
    np.testing.assert_array_equal(sliced, pairs.flat_indices(ranked, np.arange(3))[0])


def test_split_is_disjoint_and_complete():
    ranked = _varied_set()
    pairs = sample_snippet_pairs(ranked, SnippetConfig(n_pairs=500), np.random.default_rng(0))
    train, held = pairs.split(0.2, np.random.default_rng(1))
    assert len(train) == 400 and len(held) == 100

    def key(p: SnippetPairs) -> set[tuple[int, ...]]:
        return {tuple(row) for row in np.column_stack([p.trajectory, p.start, p.length, p.label])}

    assert len(key(pairs)) == 500, "no duplicate pairs, so the set checks below see every pair"
    assert not key(train) & key(held)
    assert key(train) | key(held) == key(pairs)
    everything, nothing = pairs.split(0.0, np.random.default_rng(1))
    assert len(everything) == 500 and len(nothing) == 0
    kept, held = pairs.take(np.arange(2)).split(0.01, np.random.default_rng(1))
    assert len(kept) == 1 and len(held) == 1
    kept, held = pairs.take(np.arange(1)).split(0.5, np.random.default_rng(1))
    assert len(kept) == 1 and len(held) == 0
    with pytest.raises(ConfigError, match="fraction"):
        pairs.split(1.0, np.random.default_rng(1))


def test_snippet_pairs_validate_shapes():
    with pytest.raises(DataError, match="shape"):
        SnippetPairs(trajectory=np.zeros((3, 2)), start=np.zeros((3, 2)), length=np.ones(3), label=np.zeros(2))
    with pytest.raises(DataError, match="trajectories >= 0"):
        SnippetPairs(trajectory=[[0, -1]], start=[[0, 0]], length=[1], label=[0])
    with pytest.raises(DataError, match="labels 0 or 1"):
        SnippetPairs(trajectory=[[0, 1]], start=[[0, 0]], length=[1], label=[2])


def test_snippet_pairs_must_fit_the_ranked_set():
    ranked = _varied_set()  # trajectory lengths 400, 350, 500, 120, 60
    pairs = SnippetPairs(trajectory=[[0, 4], [2, 3]], start=[[340, 0], [0, 100]], length=[60, 20], label=[0, 1])
    pairs.check_fits(ranked)  # both snippets of both pairs end exactly at or before a trajectory's end
    with pytest.raises(DataError, match="snippet pair 1: snippet 1 .*steps 100 to 120.* trajectory 3 .120 steps"):
        SnippetPairs(pairs.trajectory, pairs.start, pairs.length + [0, 1], pairs.label).check_fits(ranked)
    with pytest.raises(DataError, match="index trajectory 4 but the ranked set has 4"):
        pairs.check_fits(RankedSet(ranked.pool, ranked.trajectories[:4]))
    sampled = sample_snippet_pairs(
        ranked, SnippetConfig(n_pairs=200, min_length=50, max_length=60), np.random.default_rng(0)
    )
    sampled.check_fits(ranked)


def test_absorbing_snippets_run_past_a_terminated_end_only_and_rank_its_padding_as_its_last_step():
    rng = np.random.default_rng(0)
    states = [rng.normal(size=(n, 3)).astype(np.float32) for n in (15, 80, 60)]
    ranked = RankedSet.from_observations(states, [0.0, 2.0, 1.0], terminated=[True, False, True])
    config = SnippetConfig(n_pairs=500, min_length=5, max_length=20, termination="absorbing")
    pairs = sample_snippet_pairs(ranked, config, np.random.default_rng(1))
    pairs.check_fits(ranked)
    ends = pairs.start + pairs.length[:, None]
    past = ends > ranked.lengths[pairs.trajectory]
    assert past.any() and ranked.terminated[pairs.trajectory[past]].all(), "only terminated trajectories overrun"
    assert (ends <= ranked.lengths[pairs.trajectory] + config.max_length - 1).all()
    real = pairs.real_steps(ranked, np.arange(len(pairs)))
    assert (real.max(axis=1) > 0).all(), "pairs of two wholly absorbing snippets are dropped"
    indices, segments = pairs.flat_indices(ranked, np.arange(len(pairs)))
    np.testing.assert_array_equal(np.bincount(segments, minlength=2 * len(pairs)), real.reshape(-1))
    for p in range(len(pairs)):  # labels from ranks padded with the trajectory's last rank
        sums = []
        for side in (0, 1):
            t = ranked.trajectories[pairs.trajectory[p, side]]
            padded = np.concatenate([t.ranks, np.full(config.max_length, t.ranks[-1])])
            sums.append(padded[pairs.start[p, side]: pairs.start[p, side] + pairs.length[p]].sum())
        assert pairs.label[p] == int(sums[1] > sums[0])
    cut = sample_snippet_pairs(ranked, SnippetConfig(n_pairs=500, min_length=5, max_length=20),
                               np.random.default_rng(1))
    assert not cut.absorbing and (cut.start + cut.length[:, None] <= ranked.lengths[cut.trajectory]).all()
    with pytest.raises(DataError, match="runs past the end"):
        SnippetPairs(pairs.trajectory, pairs.start, pairs.length, pairs.label).check_fits(ranked)


def test_an_offspring_ends_in_a_termination_when_its_shorter_parent_did():
    from genil.core.genetic import GeneticConfig, breed, initial_ranked_set

    rng = np.random.default_rng(0)
    bad, good = rng.normal(size=(30, 3)).astype(np.float32), rng.normal(size=(90, 3)).astype(np.float32)
    for flags in [(True, False), (False, False)]:
        ranked, _ = breed(initial_ranked_set(bad, good, GeneticConfig(), flags), GeneticConfig(), np.random.default_rng(1))
        offspring = ranked.trajectories[2:]
        assert all(len(t) == 30 for t in offspring) and all(t.terminated == flags[0] for t in offspring)
