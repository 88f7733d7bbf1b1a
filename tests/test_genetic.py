"""Properties of the GA: block lengths, provenance of every step, selection, determinism, errors."""

from __future__ import annotations

import numpy as np
import pytest

from genil.core.genetic import (
    GeneticConfig,
    GeneticSelectionError,
    Offspring,
    breed,
    crossover_and_mutate,
    initial_ranked_set,
)
from genil.core.ranking import RankedSet
from genil.infra.errors import ConfigError


def _demos(length: int = 1000, obs_shape: tuple[int, ...] = (17,), dtype=np.float32, n_ranks: int = 6) -> RankedSet:
    rng = np.random.default_rng(123)
    bad = rng.normal(size=(length, *obs_shape)).astype(dtype)
    good = rng.normal(size=(length, *obs_shape)).astype(dtype)
    return initial_ranked_set(bad, good, GeneticConfig(n_ranks=n_ranks))


def test_initial_ranked_set_ranks_demos_zero_and_r():
    demos = _demos(length=50, n_ranks=4)
    assert [t.mean_rank for t in demos.trajectories] == [0.0, 4.0]
    assert [t.origin for t in demos.trajectories] == ["demo", "demo"]
    assert demos.pool.shape == (100, 17)


def test_intervals_and_quotas():
    config = GeneticConfig(n_offspring=12, n_ranks=6, interval_halfwidth=0.25)
    np.testing.assert_allclose(config.intervals(), [[k - 0.25, k + 0.25] for k in range(1, 6)])
    quotas = config.quotas()
    assert quotas.sum() == 12 and quotas.max() - quotas.min() <= 1
    assert GeneticConfig(n_offspring=2, n_ranks=6).quotas().sum() == 2


def test_block_lengths_are_uniform_on_one_to_crossover_step():
    """Inclusive upper bound: every length 1..9 appears, with frequencies ~1/9 (chi-square, df = 8)."""
    config = GeneticConfig(crossover_step=9, p_mutation=0.0)
    demos = _demos()
    x, y = demos.trajectories
    rng = np.random.default_rng(0)
    # The last block of each offspring is cut to fit the trajectory, so leave it out.
    lengths = np.concatenate(
        [crossover_and_mutate(x, y, len(demos.pool), config, rng)["block_lengths"][:-1] for _ in range(20)]
    )
    counts = np.bincount(lengths, minlength=10)[1:]
    assert lengths.min() == 1 and lengths.max() == 9 and (counts > 0).all()
    expected = len(lengths) / 9
    chi_square = float(((counts - expected) ** 2 / expected).sum())
    assert chi_square < 26.12, f"chi-square {chi_square:.1f} over {len(lengths)} blocks, counts {counts}"


@pytest.mark.parametrize("crossover_step", [1, 2, 30])
def test_block_lengths_sum_to_offspring_length_and_stay_in_range(crossover_step):
    config = GeneticConfig(crossover_step=crossover_step)
    demos = _demos(length=300)
    x, y = demos.trajectories
    child = Offspring(origin="offspring", parents=(0, 1),
                      **crossover_and_mutate(x, y, len(demos.pool), config, np.random.default_rng(1)))
    assert child.block_lengths.sum() == len(child) == 300
    assert child.block_lengths.min() >= 1 and child.block_lengths.max() <= crossover_step
    if crossover_step > 1:
        assert child.block_lengths[:-1].max() > 1


def test_breed_returns_demos_then_k_offspring_in_intervals():
    config = GeneticConfig()
    demos = _demos()
    ranked, log = breed(demos, config, np.random.default_rng(0))
    assert ranked.pool is demos.pool
    assert ranked.trajectories[:2] == demos.trajectories
    offspring = ranked.trajectories[2:]
    assert len(offspring) == config.n_offspring
    assert all(isinstance(child, Offspring) and child.origin == "offspring" for child in offspring)
    intervals = config.intervals()
    per_interval = np.zeros(len(intervals), dtype=np.int64)
    for child in offspring:
        inside = np.flatnonzero((intervals[:, 0] <= child.mean_rank) & (child.mean_rank <= intervals[:, 1]))
        assert len(inside) == 1, child.mean_rank
        per_interval[inside[0]] += 1
    np.testing.assert_array_equal(per_interval, config.quotas())
    np.testing.assert_array_equal(log.accepted, config.quotas())
    rejected = log.rejected_no_crossover + log.rejected_outside_intervals + log.rejected_quota_full
    assert log.attempts == rejected + config.n_offspring


def test_every_step_comes_from_a_parent_block_or_a_mutation():
    """Non-mutated blocks copy (index, rank) wholesale from one parent at the same time steps."""
    config = GeneticConfig(p_mutation=0.2)
    ranked, _ = breed(_demos(), config, np.random.default_rng(3))
    n_pool = len(ranked.pool)
    saw_mutation = saw_grandchild = False
    for k, child in enumerate(ranked.trajectories[2:], start=2):
        x, y = (ranked.trajectories[p] for p in child.parents)
        assert child.parents[0] != child.parents[1] and max(child.parents) < k
        saw_grandchild |= max(child.parents) >= 2
        assert len(child) == min(len(x), len(y))
        assert child.indices.min() >= 0 and child.indices.max() < n_pool
        ends = np.cumsum(child.block_lengths)
        for start, end in zip(ends - child.block_lengths, ends, strict=True):
            steps = slice(start, end)
            mutated = child.mutated[steps]
            assert mutated.all() or not mutated.any(), "mutation replaces whole blocks"
            if mutated.any():
                saw_mutation = True
                block_ranks = child.ranks[steps]
                assert (block_ranks == block_ranks[0]).all() and block_ranks[0] in range(config.n_ranks + 1)
                continue
            from_x = (child.indices[steps] == x.indices[steps]).all() and (child.ranks[steps] == x.ranks[steps]).all()
            from_y = (child.indices[steps] == y.indices[steps]).all() and (child.ranks[steps] == y.ranks[steps]).all()
            assert from_x or from_y
    assert saw_mutation and saw_grandchild


def test_no_mutation_means_no_mutated_steps_and_only_demo_rows():
    ranked, _ = breed(_demos(), GeneticConfig(p_mutation=0.0), np.random.default_rng(4))
    for child in ranked.trajectories[2:]:
        assert not child.mutated.any()
        assert set(np.unique(child.ranks)) <= {0.0, 6.0}


def test_same_seed_same_offspring_other_seed_different():
    demos = _demos()
    first, _ = breed(demos, GeneticConfig(), np.random.default_rng(7))
    again, _ = breed(demos, GeneticConfig(), np.random.default_rng(7))
    other, _ = breed(demos, GeneticConfig(), np.random.default_rng(8))
    for a, b in zip(first.trajectories[2:], again.trajectories[2:], strict=True):
        np.testing.assert_array_equal(a.indices, b.indices)
        np.testing.assert_array_equal(a.ranks, b.ranks)
        np.testing.assert_array_equal(a.mutated, b.mutated)
        assert a.parents == b.parents and a.weight == b.weight
    assert any(
        not np.array_equal(a.indices, b.indices)
        for a, b in zip(first.trajectories[2:], other.trajectories[2:], strict=True)
    )


def test_state_vectors_and_frame_stacks_give_identical_offspring():
    config = GeneticConfig()
    states = _demos(length=200, obs_shape=(17,), dtype=np.float32)
    frames = _demos(length=200, obs_shape=(84, 84, 4), dtype=np.uint8)
    from_states, _ = breed(states, config, np.random.default_rng(5))
    from_frames, _ = breed(frames, config, np.random.default_rng(5))
    assert from_frames.pool is frames.pool and from_frames.pool.dtype == np.uint8
    for a, b in zip(from_states.trajectories, from_frames.trajectories, strict=True):
        np.testing.assert_array_equal(a.indices, b.indices)
        np.testing.assert_array_equal(a.ranks, b.ranks)
    assert from_frames.gather(from_frames.trajectories[2].indices).shape == (200, 84, 84, 4)


def test_offspring_of_unequal_parents_is_as_long_as_the_shorter():
    config = GeneticConfig()
    rng = np.random.default_rng(0)
    demos = initial_ranked_set(rng.normal(size=(150, 3)), rng.normal(size=(400, 3)), config)
    ranked, _ = breed(demos, config, np.random.default_rng(1))
    assert all(len(child) == 150 for child in ranked.trajectories[2:])


def test_zero_crossover_rate_raises_a_clear_error():
    with pytest.raises(GeneticSelectionError, match="genetic.p_crossover is 0") as excinfo:
        breed(_demos(length=50), GeneticConfig(p_crossover=0.0), np.random.default_rng(0))
    assert isinstance(excinfo.value, ConfigError)


def test_unfillable_intervals_fail_after_max_attempts():
    """One block spans the whole trajectory, so every offspring copies a demo: mean rank 0 or R."""
    config = GeneticConfig(crossover_step=10**6, p_mutation=0.0, interval_halfwidth=0.01, max_attempts=300)
    with pytest.raises(GeneticSelectionError) as excinfo:
        breed(_demos(length=100), config, np.random.default_rng(0))
    message = str(excinfo.value)
    assert "300 attempts" in message and "[0.99, 1.01] (0/2)" in message
    for fix in ("genetic.max_attempts", "genetic.interval_halfwidth", "genetic.n_offspring"):
        assert fix in message
    assert excinfo.value.log.attempts == 300 and excinfo.value.log.accepted.sum() == 0


@pytest.mark.parametrize(
    "field, value",
    [
        ("n_offspring", 0),
        ("n_offspring", 2.5),
        ("n_ranks", 1),
        ("crossover_step", 0),
        ("p_crossover", 1.5),
        ("p_crossover", -0.1),
        ("p_mutation", float("nan")),
        ("p_mutation", 2),
        ("interval_halfwidth", 0.0),
        ("interval_halfwidth", 0.6),
        ("max_attempts", 0),
        ("max_attempts", True),
    ],
)
def test_invalid_config_names_the_field(field, value):
    with pytest.raises(ConfigError, match=f"genetic.{field} "):
        GeneticConfig(**{field: value})
