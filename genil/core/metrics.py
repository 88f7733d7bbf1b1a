"""Extrapolation metrics: how well a learned reward ranks *unseen* trajectories.

Every function takes per-trajectory arrays of shape ``(n,)`` over the unseen
trajectories (rollouts of checkpoints worse and better than the demos): the
true return, the return predicted by the learned reward (sum of ``r_theta``
over the trajectory's states) and the episode length. Results are floats,
NaN where undefined (fewer than 3 trajectories, constant input); only
malformed input (wrong shape, NaN, non-positive length) raises
:class:`~genil.infra.errors.DataError`.

Length confound: when better policies also survive longer (Hopper), *any*
positive per-state reward summed over an episode correlates with true return.
So beside the plain correlations we report ``spearman_length_only`` (what a
pure step counter would score), ``partial_spearman_length`` (rank correlation
with episode length partialled out) and ``spearman_common_length`` (rank
correlation of returns cut to a common length, computed by the caller).

Beyond the demos: the paper's claim is extrapolation *past* the demonstrator,
so :func:`beyond_demo_metrics` scores the unseen trajectories whose true
return lies above the good demo's (or below the bad demo's) on their own.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats as sps

from genil.estimators.stats import as_sample
from genil.infra.errors import DataError

MIN_TRAJECTORIES = 3
"""Correlations over fewer trajectories are reported as NaN."""

_RESIDUAL_RTOL = 1e-9
"""A residual vector this small relative to the centred ranks is treated as zero."""


def _is_constant(x: NDArray[np.float64]) -> bool:
    return bool(np.all(x == x[0]))


def _correlation(
    test: Callable[[NDArray[np.float64], NDArray[np.float64]], Any],
    x: NDArray[np.float64],
    y: NDArray[np.float64],
) -> float:
    """``test(x, y).statistic`` for shapes ``(n,), (n,)``; NaN if ``n < 3`` or an input is constant."""
    if x.size < MIN_TRAJECTORIES or _is_constant(x) or _is_constant(y):
        return float("nan")
    return float(test(x, y).statistic)


def _paired(named: dict[str, ArrayLike]) -> list[NDArray[np.float64]]:
    """Validate same-length 1-D finite arrays, shape ``(n,)`` each; the error names the input."""
    arrays = [as_sample(values, name) for name, values in named.items()]
    sizes = {name: a.size for name, a in zip(named, arrays, strict=True)}
    if len(set(sizes.values())) > 1:
        raise DataError(f"per-trajectory arrays must have one length each, got sizes {sizes}")
    return arrays


def _check_lengths(lengths: NDArray[np.float64]) -> None:
    if np.any(lengths <= 0):
        raise DataError(f"lengths must be positive episode lengths, got minimum {lengths.min()}")


def normalise_returns(
    true: ArrayLike,
    predicted: ArrayLike,
    reference_true: ArrayLike | None = None,
    reference_predicted: ArrayLike | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Min-max scale true and predicted returns into ``[1, 2]``: shapes ``(n,), (n,)`` -> same.

    Each quantity is scaled on its own: ``x_norm = 1 + (x - lo) / (hi - lo)``,
    where ``lo`` / ``hi`` are the min / max of that quantity over its reference
    set *together with* the values being scaled (``reference_true`` for
    ``true``, ``reference_predicted`` for ``predicted``; default: only the
    values themselves). Pass demos and unseen trajectories as the reference so
    training and unseen points share one scale (Figure 3). Because the scaled
    values are always part of the range, every result lies in ``[1, 2]``; the
    offset 1 keeps the ratio's denominator (the true return) >= 1 even for the
    worst trajectory. A quantity with ``hi == lo`` cannot be scaled and becomes
    all NaN. The learned reward's arbitrary scale and offset cancel out.
    """
    t, p = _paired({"true": true, "predicted": predicted})

    def scale(x: NDArray[np.float64], reference: ArrayLike | None, name: str) -> NDArray[np.float64]:
        span = x if reference is None else np.concatenate([as_sample(reference, name), x])
        if span.size == 0:
            return x.copy()
        lo, hi = span.min(), span.max()
        if hi == lo:
            return np.full_like(x, np.nan)
        return 1.0 + (x - lo) / (hi - lo)

    return (
        scale(t, reference_true, "reference_true"),
        scale(p, reference_predicted, "reference_predicted"),
    )


def partial_spearman(x: ArrayLike, y: ArrayLike, control: ArrayLike) -> float:
    """Spearman partial correlation of ``x`` and ``y`` given ``control``; all shape ``(n,)``.

    Rank-transform the three (average ranks for ties), regress the ranks of
    ``x`` and of ``y`` linearly on the ranks of ``control`` (with intercept),
    and return the Pearson correlation of the two residual vectors. A constant
    ``control`` leaves plain Spearman. NaN if ``n < 3`` or a residual vector is
    (numerically) zero, i.e. ``x`` or ``y`` is a monotone function of
    ``control`` and nothing is left to correlate.
    """
    xs, ys, cs = _paired({"x": x, "y": y, "control": control})
    if xs.size < MIN_TRAJECTORIES:
        return float("nan")
    design = np.column_stack([np.ones(xs.size), sps.rankdata(cs)])
    residuals = []
    for values in (xs, ys):
        ranks = sps.rankdata(values)
        coef, *_ = np.linalg.lstsq(design, ranks, rcond=None)
        resid = ranks - design @ coef
        centred_norm = np.linalg.norm(ranks - ranks.mean())
        if np.linalg.norm(resid) <= _RESIDUAL_RTOL * max(centred_norm, 1.0):
            return float("nan")
        residuals.append(resid)
    return float(np.corrcoef(residuals[0], residuals[1])[0, 1])


def length_confound_baseline(true_returns: ArrayLike, lengths: ArrayLike) -> float:
    """Spearman between episode length and true return; shapes ``(n,), (n,)``.

    The score a reward that only counts steps (any positive constant per state)
    would get; a learned reward's plain Spearman is only evidence of
    extrapolation where it clearly beats this. NaN if ``n < 3`` or constant.
    """
    t, n = _paired({"true_returns": true_returns, "lengths": lengths})
    _check_lengths(n)
    return _correlation(sps.spearmanr, n, t)


BEYOND_DEMO_KEYS = (
    "spearman_above_good", "kendall_above_good", "n_above_good", "frac_above_good_ranked_above",
    "spearman_below_bad", "kendall_below_bad", "n_below_bad", "frac_below_bad_ranked_below",
)
"""The keys of :func:`beyond_demo_metrics`, in its order."""


def _demo_pair(values: tuple[float, float], name: str) -> tuple[float, float]:
    """Validate ``(bad, good)``: two finite numbers; the error names the argument."""
    pair = as_sample(values, name)
    if pair.size != 2:
        raise DataError(f"{name} must be (bad demo, good demo): two numbers, got {pair.size}")
    return float(pair[0]), float(pair[1])


def beyond_demo_metrics(
    true_returns: ArrayLike,
    predicted_returns: ArrayLike,
    demo_true: tuple[float, float],
    demo_predicted: tuple[float, float],
) -> dict[str, float]:
    """How a learned reward ranks the unseen trajectories outside the demos' true-return range.

    ``true_returns`` and ``predicted_returns`` have shape ``(n,)`` (the unseen
    trajectories); ``demo_true`` and ``demo_predicted`` are the ``(bad, good)``
    demos' true and predicted returns. With *above* = unseen trajectories whose
    true return exceeds the good demo's (strictly) and *below* = those whose
    true return is under the bad demo's, returns floats:

    * ``spearman_above_good``, ``kendall_above_good`` (tau-b): predicted vs true
      among *above* (NaN for fewer than 3 or constant input);
    * ``n_above_good``: how many there are;
    * ``frac_above_good_ranked_above``: the fraction of *above* whose predicted
      return exceeds the good demo's predicted return (NaN if there are none);
    * ``spearman_below_bad``, ``kendall_below_bad``, ``n_below_bad`` and
      ``frac_below_bad_ranked_below`` (predicted return under the bad demo's):
      the same below the bad demo.
    """
    t, p = _paired({"true_returns": true_returns, "predicted_returns": predicted_returns})
    bad_true, good_true = _demo_pair(demo_true, "demo_true")
    bad_predicted, good_predicted = _demo_pair(demo_predicted, "demo_predicted")
    result: dict[str, float] = {}
    for side, outside, ranked_outside, fraction in (
        ("above_good", t > good_true, p > good_predicted, "frac_above_good_ranked_above"),
        ("below_bad", t < bad_true, p < bad_predicted, "frac_below_bad_ranked_below"),
    ):
        n = int(np.count_nonzero(outside))
        result[f"spearman_{side}"] = _correlation(sps.spearmanr, p[outside], t[outside])
        result[f"kendall_{side}"] = _correlation(sps.kendalltau, p[outside], t[outside])
        result[f"n_{side}"] = float(n)
        result[fraction] = float(np.mean(ranked_outside[outside])) if n else float("nan")
    return {key: result[key] for key in BEYOND_DEMO_KEYS}


def extrapolation_metrics(
    true_returns: ArrayLike,
    predicted_returns: ArrayLike,
    lengths: ArrayLike,
    *,
    true_common: ArrayLike | None = None,
    predicted_common: ArrayLike | None = None,
    reference_true: ArrayLike | None = None,
    reference_predicted: ArrayLike | None = None,
    demo_true: tuple[float, float] | None = None,
    demo_predicted: tuple[float, float] | None = None,
) -> dict[str, float]:
    """All extrapolation metrics of one learned reward on ``n`` unseen trajectories.

    Inputs, each of shape ``(n,)``: ``true_returns``, ``predicted_returns``,
    ``lengths`` (episode lengths, > 0); optionally ``true_common`` and
    ``predicted_common``, the same trajectories' returns over their first
    ``L`` steps (``L`` = the shortest length), given both or neither.
    ``reference_true`` / ``reference_predicted`` (any length) extend the
    normalisation range, see :func:`normalise_returns`. ``demo_true`` and
    ``demo_predicted``, the ``(bad, good)`` demos' true and predicted returns,
    are given both or neither.

    Returns floats:

    * ``pearson``, ``spearman``, ``kendall`` (tau-b): predicted vs true;
    * ``spearman_common_length``: Spearman of the cut returns (NaN if not given);
    * ``partial_spearman_length``: :func:`partial_spearman` of predicted vs
      true controlling for episode length;
    * ``spearman_length_only``: :func:`length_confound_baseline`;
    * ``ratio``: the paper's extrapolation accuracy ``mean(pred_norm / true_norm)``,
      each trajectory divided by its *own* normalised true return (1 is ideal);
    * ``residual_std`` (``ddof=1``), ``residual_mae``: spread of
      ``pred_norm - true_norm``, the paper's "compactness" (0 is ideal);
    * ``n_trajectories``;
    * the :data:`BEYOND_DEMO_KEYS` of :func:`beyond_demo_metrics` (all NaN
      when the demo returns are not given).

    Correlations are NaN for ``n < 3`` or constant input; ``ratio`` and the
    residuals are NaN when a quantity has no range to normalise over.
    """
    t, p, n_len = _paired({"true_returns": true_returns, "predicted_returns": predicted_returns, "lengths": lengths})
    _check_lengths(n_len)
    if (true_common is None) != (predicted_common is None):
        raise DataError("give both true_common and predicted_common (returns cut to a common length) or neither")
    common = float("nan")
    if true_common is not None and predicted_common is not None:
        tc, pc = _paired({"true_common": true_common, "predicted_common": predicted_common})
        if tc.size != t.size:
            raise DataError(f"true_common has {tc.size} trajectories, true_returns has {t.size}; they must match")
        common = _correlation(sps.spearmanr, pc, tc)
    if (demo_true is None) != (demo_predicted is None):
        raise DataError("give both demo_true and demo_predicted (the bad and good demos' returns) or neither")
    beyond = dict.fromkeys(BEYOND_DEMO_KEYS, float("nan"))
    if demo_true is not None and demo_predicted is not None:
        beyond = beyond_demo_metrics(t, p, demo_true, demo_predicted)
    return {
        "pearson": _correlation(sps.pearsonr, p, t),
        "spearman": _correlation(sps.spearmanr, p, t),
        "kendall": _correlation(sps.kendalltau, p, t),
        "spearman_common_length": common,
        "partial_spearman_length": partial_spearman(p, t, n_len),
        "spearman_length_only": length_confound_baseline(t, n_len),
        **_ratio_and_residuals(t, p, reference_true, reference_predicted),
        "n_trajectories": float(t.size),
        **beyond,
    }


def _ratio_and_residuals(t: NDArray[np.float64], p: NDArray[np.float64], reference_true: ArrayLike | None,
                         reference_predicted: ArrayLike | None) -> dict[str, float]:
    """``ratio``, ``residual_std``, ``residual_mae`` of :func:`extrapolation_metrics`; ``t``, ``p`` shape ``(n,)``."""
    nan = float("nan")
    if not t.size:
        return {"ratio": nan, "residual_std": nan, "residual_mae": nan}
    true_norm, pred_norm = normalise_returns(t, p, reference_true, reference_predicted)
    residual = pred_norm - true_norm
    return {"ratio": float(np.mean(pred_norm / true_norm)),
            "residual_std": float(np.std(residual, ddof=1)) if t.size > 1 else nan,
            "residual_mae": float(np.mean(np.abs(residual)))}
