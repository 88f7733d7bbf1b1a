"""The demonstrator-level statistics are valid on nested data, and the seed-level ones are not (simulation).

Synthetic data sets of the benchmark's design: per method and run, score =
method mean + demonstrator effect (shared by both methods) + method ×
demonstrator interaction + seed noise, with the demonstrator carrying 60 % of
a run's variance (ICC 0.6) and no method effect. Every statistic is the
library's own, applied to all data sets at once. Print the rates with
``pytest tests/test_nested_validity.py -s`` (the larger runs: ``-m slow``).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as sps

from genil.estimators.nested import paired_t, t_interval
from genil.views.planner import paired_power

ICC = 0.6


def simulate(rng: np.random.Generator, sets: int, demonstrators: int, seeds: int, *, shared: float = 0.5,
             effect: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Scores of methods A and B, each of shape ``(sets, demonstrators, seeds)``; run variance 1, ICC 0.6.

    ``shared`` is the demonstrator effect's share of the demonstrator variance (the rest is the
    method × demonstrator interaction); A's true mean exceeds B's by ``effect``.
    """
    between = ICC * np.array([shared, 1.0 - shared])
    u = rng.normal(0.0, np.sqrt(between[0]), (sets, demonstrators, 1))
    a = u + rng.normal(0.0, np.sqrt(between[1]), (sets, demonstrators, 1)) + effect
    b = u + rng.normal(0.0, np.sqrt(between[1]), (sets, demonstrators, 1))
    noise = np.sqrt(1.0 - ICC)
    return (a + rng.normal(0.0, noise, (sets, demonstrators, seeds)),
            b + rng.normal(0.0, noise, (sets, demonstrators, seeds)))


def seed_bootstrap_cover(runs: np.ndarray, truth: float, rng: np.random.Generator, resamples: int = 500) -> float:
    """How often the seed-level percentile bootstrap of the mean (runs as independent) covers ``truth``; ``runs`` (sets, n)."""
    sets, n = runs.shape
    covered = 0
    for chunk in np.array_split(np.arange(sets), max(1, sets // 250)):
        draws = np.take_along_axis(runs[chunk, None, :], rng.integers(0, n, (len(chunk), resamples, n)), axis=2)
        low, high = np.quantile(draws.mean(axis=2), [0.025, 0.975], axis=1)
        covered += int(np.sum((low <= truth) & (truth <= high)))
    return covered / sets


def two_stage_bootstrap_cover(diffs_by_run: tuple[np.ndarray, np.ndarray], rng: np.random.Generator,
                              resamples: int = 500) -> float:
    """Coverage of 0 by the paired two-stage percentile bootstrap (demonstrators, then seeds within each)."""
    a, b = diffs_by_run
    sets, g, s = a.shape
    covered = 0
    for chunk in np.array_split(np.arange(sets), max(1, sets // 100)):
        pick = rng.integers(0, g, (len(chunk), resamples, g))
        rows = np.arange(len(chunk))[:, None, None]
        means = []
        for x in (a[chunk], b[chunk]):
            drawn = x[rows, pick]  # (chunk, resamples, g, s)
            seeds = rng.integers(0, s, drawn.shape)
            means.append(np.take_along_axis(drawn, seeds, axis=3).mean(axis=(2, 3)))
        low, high = np.quantile(means[0] - means[1], [0.025, 0.975], axis=1)
        covered += int(np.sum((low <= 0.0) & (0.0 <= high)))
    return covered / sets


def rates(demonstrators: int, seeds: int, sets: int, seed: int, shared: float = 0.5) -> dict[str, float]:
    """False-positive and coverage rates of the new and the old analysis on ``sets`` null data sets."""
    rng = np.random.default_rng(seed)
    a, b = simulate(rng, sets, demonstrators, seeds, shared=shared)
    test = paired_t(a.mean(axis=2) - b.mean(axis=2))
    _, low, high = t_interval(a.mean(axis=2))
    welch = sps.ttest_ind(a.reshape(sets, -1), b.reshape(sets, -1), axis=1, equal_var=False)
    return {
        "paired_fp": float(np.mean(test["p"] < 0.05)),
        "diff_cover": float(np.mean((test["low"] <= 0.0) & (0.0 <= test["high"]))),
        "mean_cover": float(np.mean((low <= 0.0) & (0.0 <= high))),
        "welch_fp": float(np.mean(welch.pvalue < 0.05)),
        "seed_bootstrap_cover": seed_bootstrap_cover(a.reshape(sets, -1), 0.0, rng),
    }


@pytest.mark.parametrize("demonstrators, seeds", [(10, 2), (20, 1)])
def test_the_paired_test_and_its_interval_are_valid(demonstrators, seeds):
    got = rates(demonstrators, seeds, sets=4000, seed=demonstrators)
    print(f"\n{demonstrators} x {seeds}: {got}")
    assert 0.03 <= got["paired_fp"] <= 0.07
    assert 0.93 <= got["diff_cover"] <= 0.97
    assert 0.93 <= got["mean_cover"] <= 0.97


def test_the_seed_level_analysis_can_be_told_apart():
    got = rates(10, 2, sets=2000, seed=1)
    print(f"\n10 x 2, seed level: {got}")
    assert got["seed_bootstrap_cover"] < 0.93, "seeds as independent units: the interval is too narrow"
    assert 0.93 <= got["mean_cover"] <= 0.97
    at_five = rates(5, 2, sets=2000, seed=5)
    print(f"5 x 2: {at_five}")
    assert 0.93 <= at_five["mean_cover"] <= 0.97 and 0.93 <= at_five["diff_cover"] <= 0.97


@pytest.mark.parametrize("dz", [0.5, 0.8, 1.2])
def test_the_planners_power_is_the_simulated_rejection_rate(dz):
    """Power at Holm's most stringent level for two tasks (alpha / 2), 10 demonstrators x 2 seeds."""
    rng = np.random.default_rng(int(dz * 10))
    sd_diff = np.sqrt(2 * ICC * 0.5 + 2 * (1 - ICC) / 2)  # interaction of both methods + seed noise over 2 seeds
    a, b = simulate(rng, 4000, 10, 2, effect=dz * sd_diff)
    rejected = float(np.mean(paired_t(a.mean(axis=2) - b.mean(axis=2))["p"] < 0.025))
    predicted = float(paired_power(dz, 10, 0.025))
    print(f"\nd_z {dz}: predicted {predicted:.3f}, simulated {rejected:.3f}")
    assert abs(predicted - rejected) <= 0.05


@pytest.mark.slow
@pytest.mark.parametrize("shared", [0.1, 0.5, 0.9])
@pytest.mark.parametrize("demonstrators, seeds", [(5, 2), (10, 2), (20, 1)])
def test_rates_over_designs_and_variance_splits(demonstrators, seeds, shared):
    got = rates(demonstrators, seeds, sets=20000, seed=demonstrators + int(10 * shared), shared=shared)
    print(f"\n{demonstrators} x {seeds}, shared {shared}: {got}")
    assert 0.04 <= got["paired_fp"] <= 0.06
    assert 0.94 <= got["diff_cover"] <= 0.96 and 0.94 <= got["mean_cover"] <= 0.96


@pytest.mark.slow
@pytest.mark.parametrize("demonstrators, seeds", [(5, 2), (10, 2), (20, 1)])
def test_a_two_stage_percentile_bootstrap_under_covers_with_few_demonstrators(demonstrators, seeds):
    rng = np.random.default_rng(demonstrators)
    cover = two_stage_bootstrap_cover(simulate(rng, 2000, demonstrators, seeds), rng)
    print(f"\n{demonstrators} x {seeds}: two-stage bootstrap covers {cover:.3f}")
    assert cover < 0.95
