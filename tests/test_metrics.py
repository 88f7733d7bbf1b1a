"""Tests for genil.core.metrics: correlations, the paper's ratio, the length confound."""

from __future__ import annotations

import math

import numpy as np
import pytest

from genil.core.metrics import (
    BEYOND_DEMO_KEYS,
    beyond_demo_metrics,
    extrapolation_metrics,
    length_confound_baseline,
    normalise_returns,
    partial_spearman,
)
from genil.infra.errors import DataError

KEYS = {
    "pearson",
    "spearman",
    "kendall",
    "spearman_common_length",
    "partial_spearman_length",
    "spearman_length_only",
    "ratio",
    "residual_std",
    "residual_mae",
    "n_trajectories",
    *BEYOND_DEMO_KEYS,
}


def test_monotone_predictions_rank_perfectly() -> None:
    true = np.array([10.0, 250.0, 300.0, 1200.0, 1500.0, 4000.0])
    lengths = np.array([100.0, 200.0, 1000.0, 1000.0, 1000.0, 1000.0])
    m = extrapolation_metrics(true, np.exp(true / 1000.0), lengths)
    assert set(m) == KEYS
    assert m["spearman"] == pytest.approx(1.0) and m["kendall"] == pytest.approx(1.0)
    assert m["pearson"] < 1.0
    assert m["n_trajectories"] == 6.0
    assert math.isnan(m["spearman_common_length"])  # not given


def test_ratio_is_one_when_predictions_equal_truth() -> None:
    true = np.array([-50.0, 0.0, 400.0, 1000.0])
    m = extrapolation_metrics(true, true.copy(), np.full(4, 1000.0))
    assert m["ratio"] == pytest.approx(1.0)
    assert m["residual_std"] == pytest.approx(0.0) and m["residual_mae"] == pytest.approx(0.0)
    # The learned reward's scale and offset are arbitrary: they cancel out.
    assert extrapolation_metrics(true, 3.0 * true - 7.0, np.full(4, 1000.0))["ratio"] == pytest.approx(1.0)


def test_ratio_divides_by_each_trajectorys_own_true_return() -> None:
    true, pred = np.array([0.0, 1.0, 2.0]), np.array([0.0, 2.0, 1.0])
    # pred_norm = (1, 2, 1.5), true_norm = (1, 1.5, 2)
    m = extrapolation_metrics(true, pred, np.ones(3))
    assert m["ratio"] == pytest.approx(np.mean([1.0, 2.0 / 1.5, 1.5 / 2.0]))
    assert m["residual_mae"] == pytest.approx(np.mean([0.0, 0.5, 0.5]))
    assert m["residual_std"] == pytest.approx(np.std([0.0, 0.5, -0.5], ddof=1))


def test_normalise_maps_reference_min_to_one_and_max_to_two() -> None:
    true_norm, pred_norm = normalise_returns([0.0, 5.0, 10.0], [-1.0, 0.0, 1.0])
    np.testing.assert_allclose(true_norm, [1.0, 1.5, 2.0])
    np.testing.assert_allclose(pred_norm, [1.0, 1.5, 2.0])
    # A reference set (demos + unseen) fixes the scale for both quantities separately.
    true_norm, pred_norm = normalise_returns([5.0], [3.0], reference_true=[0.0, 10.0], reference_predicted=[2.0, 6.0])
    np.testing.assert_allclose(true_norm, [1.5])
    np.testing.assert_allclose(pred_norm, [1.25])
    # Values outside the reference extend the range: results always lie in [1, 2].
    true_norm, _ = normalise_returns([20.0, 10.0], [0.0, 1.0], reference_true=[0.0, 10.0])
    np.testing.assert_allclose(true_norm, [2.0, 1.5])
    assert np.isnan(normalise_returns([1.0, 1.0], [0.0, 1.0])[0]).all()


def test_reference_arguments_pass_through() -> None:
    true, pred = np.array([4.0, 6.0, 8.0]), np.array([4.0, 6.0, 8.0])
    own = extrapolation_metrics(true, pred, np.ones(3))
    shared = extrapolation_metrics(true, pred, np.ones(3), reference_true=[0.0, 10.0], reference_predicted=[0.0, 20.0])
    assert own["ratio"] == pytest.approx(1.0)
    assert shared["ratio"] < 1.0  # predictions sit lower in their (wider) range


def test_partial_spearman_removes_the_length_confound() -> None:
    rng = np.random.default_rng(0)
    n = 300
    lengths = rng.integers(100, 1001, size=n).astype(float)
    quality = rng.normal(size=n)
    true = lengths + 60.0 * quality  # survival dominates the true return
    step_counter = lengths * (1.0 + 0.01 * rng.normal(size=n))  # positive per-step reward, no skill
    confounded = extrapolation_metrics(true, step_counter, lengths)
    assert confounded["spearman"] > 0.8
    assert confounded["spearman_length_only"] > 0.8
    assert abs(confounded["partial_spearman_length"]) < 0.15

    skilled = lengths + 60.0 * quality + 10.0 * rng.normal(size=n)  # also sees quality
    extrapolating = extrapolation_metrics(true, skilled, lengths)
    assert extrapolating["partial_spearman_length"] > 0.8


def test_exact_step_counter_has_no_partial_correlation_and_cut_returns_expose_it() -> None:
    lengths = np.array([100.0, 200.0, 300.0, 400.0, 500.0])
    true = lengths + np.array([5.0, -3.0, 8.0, 1.0, -2.0])
    m = extrapolation_metrics(
        true,
        lengths.copy(),
        lengths,
        true_common=np.array([40.0, 10.0, 55.0, 30.0, 20.0]),
        predicted_common=np.full(5, 100.0),
    )
    assert m["spearman"] == pytest.approx(1.0)
    assert math.isnan(m["partial_spearman_length"])  # a function of length only
    assert math.isnan(m["spearman_common_length"])  # equal cut predictions: no ranking


def test_partial_spearman_with_constant_control_is_plain_spearman() -> None:
    rng = np.random.default_rng(2)
    x, y = rng.normal(size=20), rng.normal(size=20)
    m = extrapolation_metrics(y, x, np.full(20, 1000.0))
    assert m["partial_spearman_length"] == pytest.approx(m["spearman"])
    assert math.isnan(m["spearman_length_only"])
    assert partial_spearman(x, y, np.arange(20.0)) == pytest.approx(partial_spearman(np.exp(x), y, np.arange(20.0)))


def test_length_confound_baseline() -> None:
    lengths = np.array([10.0, 20.0, 30.0, 40.0])
    assert length_confound_baseline(lengths * 2 + 1, lengths) == pytest.approx(1.0)
    assert length_confound_baseline(-lengths, lengths) == pytest.approx(-1.0)


@pytest.mark.parametrize("n", [0, 1, 2])
def test_too_few_trajectories_give_nan_not_errors(n: int) -> None:
    true = np.arange(n, dtype=float)
    m = extrapolation_metrics(true, true * 2, np.arange(1, n + 1, dtype=float))
    for key in ("pearson", "spearman", "kendall", "partial_spearman_length", "spearman_length_only"):
        assert math.isnan(m[key]), key
    assert m["n_trajectories"] == float(n)


def test_constant_input_gives_nan_not_errors() -> None:
    m = extrapolation_metrics(np.arange(5.0), np.ones(5), np.full(5, 10.0))
    assert math.isnan(m["spearman"]) and math.isnan(m["pearson"]) and math.isnan(m["ratio"])


def test_malformed_input_raises_data_error() -> None:
    with pytest.raises(DataError, match="sizes"):
        extrapolation_metrics([1.0, 2.0, 3.0], [1.0, 2.0], [1.0, 1.0, 1.0])
    with pytest.raises(DataError, match="NaN"):
        extrapolation_metrics([1.0, float("nan"), 3.0], [1.0, 2.0, 3.0], [1.0, 1.0, 1.0])
    with pytest.raises(DataError, match="positive"):
        extrapolation_metrics([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [1.0, 0.0, 1.0])
    with pytest.raises(DataError, match="both"):
        extrapolation_metrics([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [1.0, 1.0, 1.0], true_common=[1.0, 2.0, 3.0])


# Demos: bad (true 1, predicted 0), good (true 10, predicted 10). Unseen, as (true, predicted):
# above the good demo (true > 10): (12, 9), (15, 8), (20, 20); in range: (5, 4), (10, 30) (equal
# to the good demo's true return: not above); below the bad demo (true < 1): (0, 1), (-3, -1), (-8, -5).
BEYOND_TRUE = np.array([12.0, 5.0, 0.0, 15.0, 10.0, -3.0, 20.0, -8.0])
BEYOND_PREDICTED = np.array([9.0, 4.0, 1.0, 8.0, 30.0, -1.0, 20.0, -5.0])
BEYOND_DEMOS = {"demo_true": (1.0, 10.0), "demo_predicted": (0.0, 10.0)}


def test_beyond_demo_metrics_on_a_constructed_case() -> None:
    m = beyond_demo_metrics(BEYOND_TRUE, BEYOND_PREDICTED, **BEYOND_DEMOS)
    assert list(m) == list(BEYOND_DEMO_KEYS)
    # Above: true ranks (1, 2, 3), predicted ranks (2, 1, 3): rho = 1 - 6 * (1 + 1) / (3 * 8) = 0.5;
    # one discordant pair (12 vs 15) of three: tau = (2 - 1) / 3. Only 20 > 10 is predicted above.
    assert m["n_above_good"] == 3.0
    assert m["spearman_above_good"] == pytest.approx(0.5)
    assert m["kendall_above_good"] == pytest.approx(1.0 / 3.0)
    assert m["frac_above_good_ranked_above"] == pytest.approx(1.0 / 3.0)
    # Below: predictions (1, -1, -5) order (0, -3, -8) perfectly; -1 and -5 are under the bad demo's 0.
    assert m["n_below_bad"] == 3.0
    assert m["spearman_below_bad"] == pytest.approx(1.0) and m["kendall_below_bad"] == pytest.approx(1.0)
    assert m["frac_below_bad_ranked_below"] == pytest.approx(2.0 / 3.0)


def test_beyond_demo_correlations_need_three_trajectories_and_fractions_one() -> None:
    keep = BEYOND_TRUE != 15.0  # two left above the good demo
    m = beyond_demo_metrics(BEYOND_TRUE[keep], BEYOND_PREDICTED[keep], **BEYOND_DEMOS)
    assert m["n_above_good"] == 2.0
    assert math.isnan(m["spearman_above_good"]) and math.isnan(m["kendall_above_good"])
    assert m["frac_above_good_ranked_above"] == pytest.approx(0.5)  # 20 above 10, 9 not
    assert m["spearman_below_bad"] == pytest.approx(1.0)  # the other side is unaffected

    inside = (BEYOND_TRUE >= 1.0) & (BEYOND_TRUE <= 10.0)
    m = beyond_demo_metrics(BEYOND_TRUE[inside], BEYOND_PREDICTED[inside], **BEYOND_DEMOS)
    assert m["n_above_good"] == 0.0 and m["n_below_bad"] == 0.0
    assert math.isnan(m["frac_above_good_ranked_above"]) and math.isnan(m["frac_below_bad_ranked_below"])


def test_extrapolation_metrics_include_the_beyond_demo_metrics() -> None:
    lengths = np.full(BEYOND_TRUE.size, 100.0)
    m = extrapolation_metrics(BEYOND_TRUE, BEYOND_PREDICTED, lengths, **BEYOND_DEMOS)
    assert {k: m[k] for k in BEYOND_DEMO_KEYS} == pytest.approx(
        beyond_demo_metrics(BEYOND_TRUE, BEYOND_PREDICTED, **BEYOND_DEMOS), nan_ok=True)
    without = extrapolation_metrics(BEYOND_TRUE, BEYOND_PREDICTED, lengths)
    assert all(math.isnan(without[k]) for k in BEYOND_DEMO_KEYS)
    assert without["spearman"] == m["spearman"]
    with pytest.raises(DataError, match="demo_true and demo_predicted"):
        extrapolation_metrics(BEYOND_TRUE, BEYOND_PREDICTED, lengths, demo_true=(1.0, 10.0))
    with pytest.raises(DataError, match="demo_predicted must be"):
        beyond_demo_metrics(BEYOND_TRUE, BEYOND_PREDICTED, (1.0, 10.0), (0.0,))
    with pytest.raises(DataError, match="NaN"):
        beyond_demo_metrics(BEYOND_TRUE, BEYOND_PREDICTED, (float("nan"), 10.0), (0.0, 10.0))
