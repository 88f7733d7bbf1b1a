"""The leaderboard: ``results/<preset>/LEADERBOARD.md``, one file per preset, regenerated whole from its tidy tables.

One file per preset, beside the tables it is made from, so that regenerating one preset's leaderboard
(``make smoke`` does it for ``smoke``) never rewrites another's, and the command in its header
regenerates the file exactly as it is.

Statistical units and the calibrated score are described in :mod:`genil.views.reports`.

Scores are demonstrator-normalised true returns,
``(R - R_bad) / (R_good - R_bad)``. Per task (the demonstrator the unit, the
default): the mean of the demonstrator means with a Student-t interval over
demonstrators, beside the nesting (demonstrators x seeds, ICC, effective n);
across tasks: the mean of the task means with a Welch-Satterthwaite
t-interval. With ``unit="run"`` (seeds treated as independent): the
interquartile mean over runs with a percentile bootstrap CI, and across tasks
the stratified bootstrap of the IQM, as in rliable.
The ``oracle`` and ``random_reward`` calibration rows are shown in their own
block, never ranked or aggregated.

The run-level bootstraps are seeded from ``(seed, preset, task, method)`` with
:func:`genil.infra.seeding.make_rng`, so adding a method or task leaves the other
intervals unchanged.
"""

from __future__ import annotations

import shlex
from pathlib import Path

import numpy as np
import pandas as pd

from genil.estimators.nested import stratified_t_interval, t_interval
from genil.estimators.paired import nesting
from genil.estimators.significance import AGGREGATE
from genil.estimators.stats import bootstrap_ci, iqm, stratified_bootstrap_ci
from genil.infra.provenance import mixed_hardware
from genil.infra.results import load_runs, table_path
from genil.infra.seeding import make_rng
from genil.infra.store import write_text
from genil.methods.registry import CALIBRATION
from genil.views.reports import (
    BOARD_METRICS,
    CONFIDENCE,
    MISSING,
    N_RESAMPLES,
    SCORE,
    calibrated_scores,
    ci_text,
    describe_unit,
    fmt,
    join_sorted,
    markdown_table,
    mean_extrapolation,
    natural_key,
    order_methods,
    order_tasks,
    provenance,
    unit_means,
)

LEADERBOARD_FILE = "LEADERBOARD.md"
SCORE_NAME = {"demonstrator": "mean score", "run": "IQM score"}
SCORE_NOTE = {
    "demonstrator": "- **mean score**: mean over demonstrators of each demonstrator's mean over its runs; **95% CI**: "
                    "Student's t over the demonstrator means (it covers 95% in simulation, where a bootstrap over "
                    "runs does not); across tasks the mean of the task means with a Welch–Satterthwaite t-interval.",
    "run": "- **IQM score**: interquartile mean over runs; **95% CI**: percentile bootstrap over runs "
           "({n_resamples} resamples, seed {seed}), stratified by task for the aggregate.",
}


def _iqm(x: np.ndarray) -> float:
    """IQM of ``x``; NaN when it is empty or holds a NaN (e.g. a missing calibration row)."""
    return float(iqm(x)) if x.size and np.isfinite(x).all() else np.nan


def _score(units: pd.DataFrame, per_demonstrator: np.ndarray, unit: str,
           rng: np.random.Generator) -> tuple[float, float, float]:
    """``(estimate, low, high)`` of one cell's score from its runs ``units`` (columns ``demonstrator, value``) and
    their demonstrator means ``per_demonstrator`` (shape ``(n_demonstrators,)``).

    ``unit="demonstrator"``: the mean of the demonstrator means with a t-interval over demonstrators;
    ``"run"``: the IQM over runs with a percentile bootstrap over runs (seeds treated as independent).
    """
    x = units["value"].to_numpy(np.float64)
    if unit == "run":
        low, high = bootstrap_ci(x, iqm, n_resamples=N_RESAMPLES, confidence=CONFIDENCE, seed=rng)
        return _iqm(x), low, high
    estimate, low, high = t_interval(per_demonstrator, CONFIDENCE)
    return float(estimate), float(low), float(high)


def _nesting_cells(units: pd.DataFrame) -> list[str]:
    cell = nesting(units)
    return [f"{cell['demonstrators']} × {cell['seeds']}", fmt(cell["icc"]), fmt(cell["n_eff"], 1)]


def _outcome_cells(mine: pd.DataFrame) -> list[str]:
    """What the policies of one method on one task did: mean evaluation episode length, runs collapsed below the
    bad demo (normalised score < 0, of all runs), and the median over runs of PPO's late reward per step."""
    policy = mine[mine["stage"] == "policy"]
    if policy.empty:
        return [MISSING] * 3
    scores = unit_means(policy[policy["metric"] == SCORE])["value"].to_numpy(np.float64)
    level = unit_means(policy[policy["metric"] == "ppo_reward_per_step"])["value"].to_numpy(np.float64)
    length = policy.loc[policy["metric"] == "episode_length_mean", "value"].mean()
    return [fmt(float(length), 0), f"{int((scores < 0).sum())}/{len(scores)}",
            fmt(float(np.median(level)), 3) if level.size else MISSING]


def _task_section(task: str, runs: pd.DataFrame, correlations: pd.DataFrame, calibrated: pd.DataFrame,
                  preset: str, seed: int, unit: str) -> str:
    """One task's ranking (the normalised score with its CI, the calibrated score, the nesting, the
    extrapolation metrics), then the calibration rows in their own, unranked block."""
    entries = []
    for method in order_methods(runs.loc[runs["task"] == task, "method"]):
        mine = runs[(runs["task"] == task) & (runs["method"] == method)]
        units = unit_means(mine[(mine["stage"] == "policy") & (mine["metric"] == SCORE)])
        per_demonstrator = units.groupby("demonstrator")["value"].mean().to_numpy(np.float64)
        estimate, low, high = _score(units, per_demonstrator, unit, make_rng("leaderboard", seed, preset, task, method))
        second = calibrated.loc[(calibrated["task"] == task) & (calibrated["method"] == method), "calibrated"]
        mean_return = float(mine.loc[mine["metric"] == "return_mean", "value"].mean())
        corr = correlations.loc[(task, method)] if (task, method) in correlations.index else None
        cells = [fmt(float(corr[c])) if corr is not None else MISSING for c in BOARD_METRICS]
        nested = _nesting_cells(units) if len(units) else [MISSING] * 3
        entries.append((estimate, method, [fmt(estimate, 3), ci_text(low, high, unit=f"{unit}s"),
                                           fmt(_iqm(second.to_numpy(np.float64)), 3), fmt(_iqm(per_demonstrator), 3),
                                           *nested, join_sorted(mine["demonstrator"].astype(int)), fmt(mean_return),
                                           *_outcome_cells(mine), *cells]))
    methods = [e for e in entries if e[1] not in CALIBRATION]
    ranked = sorted(methods, key=lambda e: (not np.isfinite(e[0]), -np.nan_to_num(e[0], nan=0.0)))
    rows = [[str(i + 1) if np.isfinite(e) else MISSING, f"`{m}`", *cells] for i, (e, m, cells) in enumerate(ranked)]
    header = ["rank", "method", SCORE_NAME[unit], "95% CI", "IQM calibrated", "IQM score (demonstrators)",
              "demonstrators × seeds", "ICC", "effective n", "demonstrators", "mean return", "episode length",
              "collapsed", "PPO reward per step", "Spearman",
              "Spearman of length alone", "Kendall", "partial Spearman (length)", "Spearman above good",
              "above good ranked above"]
    text = f"### {task}\n\n" + markdown_table(header, rows, "rl" + "r" * (len(header) - 2))
    references = [[f"`{m}`", *cells] for _, m, cells in entries if m in CALIBRATION]
    if references:
        text += "\nCalibration (reference policies through the same policy stage, not ranked):\n\n"
        text += markdown_table(header[1:], references)
    missing = [f"`{m}`" for m in CALIBRATION if m not in {e[1] for e in entries}]
    if missing and (calibrated["task"] == task).any():  # only where there are policy scores to calibrate
        text += (f"\nNo {' or '.join(missing)} calibration rows for this task (runs made before they existed, or "
                 f"not run), so the calibrated score is {MISSING}; add them with `python -m genil grid --tasks {task} "
                 f"--methods {' '.join(CALIBRATION)} --preset {preset} --stage policy`.\n")
    return text


def _aggregate_section(scores: pd.DataFrame, preset: str, seed: int, unit: str) -> str:
    """Across tasks (see the module docstring); only methods with scores on every task."""
    tasks = order_tasks(scores["task"])
    entries, incomplete = [], []
    scores = unit_means(scores, unit)  # per demonstrator (unit "demonstrator") or per run
    for method in order_methods(set(scores["method"]) - set(CALIBRATION)):
        mine = scores[scores["method"] == method]
        have = set(mine["task"])
        if have != set(tasks):
            incomplete.append(f"`{method}` ({len(have)} of {len(tasks)} tasks)")
            continue
        by_task = {t: mine.loc[mine["task"] == t, "value"].to_numpy(np.float64) for t in tasks}
        if unit == "demonstrator":
            estimate, low, high = stratified_t_interval(list(by_task.values()), CONFIDENCE)
        else:
            estimate, low, high = stratified_bootstrap_ci(by_task, iqm, n_resamples=N_RESAMPLES, confidence=CONFIDENCE,
                                                          seed=make_rng("leaderboard", seed, preset, AGGREGATE, method))
        if min(len(x) for x in by_task.values()) < 2:  # one unit on a task says nothing about its variability
            low = high = np.nan
        entries.append((estimate, method, low, high, len(mine)))
    entries.sort(key=lambda e: -e[0])
    rows = [[str(i + 1), f"`{m}`", fmt(e, 3), ci_text(lo, hi, unit=f"{unit}s"), str(n)] for i, (e, m, lo, hi, n) in enumerate(entries)]
    text = f"### Aggregate across tasks ({', '.join(tasks)})\n\n"
    header = ["rank", "method", SCORE_NAME[unit], "95% CI", f"{unit}s (all tasks)"]
    text += markdown_table(header, rows, "rlrrr") if rows else "No method has scores on every task.\n"
    if incomplete:
        text += f"\nNot aggregated (scores missing on some tasks): {', '.join(incomplete)}.\n"
    return text


def _preset_section(results_dir: Path, preset: str, seed: int, unit: str) -> str:
    table = load_runs(results_dir, preset, variant=None)
    runs = table[table["variant"] == "default"]
    variants = sorted(set(table["variant"]) - {"default"}, key=natural_key)
    lines = [f"## Preset `{preset}`", ""]
    if runs.empty:
        return "\n".join(lines + [f"No default-variant runs (variants present: {join_sorted(variants)}).", ""])
    scores = runs[(runs["stage"] == "policy") & (runs["metric"] == SCORE)]
    lines += [
        f"- made from: `{table_path(results_dir, preset)}`",
        f"- {provenance(runs)}; {len(scores)} evaluated policies",
        *[f"- {warning}" for warning in mixed_hardware(runs)],
    ]
    if variants:
        lines.append(f"- ablation variants in the table, not ranked here: {', '.join(f'`{v}`' for v in variants)}")
    lines.append("")
    if not scores.empty:
        lines.append(_aggregate_section(scores, preset, seed, unit))
    else:
        lines += ["No policy scores yet (run the policy stage); methods below are unranked.", ""]
    correlations = mean_extrapolation(runs)
    calibrated = calibrated_scores(runs, unit)
    for task in order_tasks(runs["task"]):
        lines.append(_task_section(task, runs, correlations, calibrated, preset, seed, unit))
    return "\n".join(lines)


def leaderboard_path(results_dir: Path, preset: str) -> Path:
    return Path(results_dir) / preset / LEADERBOARD_FILE


def write_leaderboard(results_dir: Path, preset: str, *, seed: int = 0, unit: str = "demonstrator") -> str:
    """Regenerate ``results_dir/<preset>/LEADERBOARD.md`` from that preset's tables; returns its text.

    ``preset`` must have results (else :class:`DataError`). ``seed`` seeds every
    bootstrap; ``unit`` is ``run`` or ``demonstrator`` (see the module docstring).
    """
    load_runs(results_dir, preset, variant=None)  # the requested preset must exist
    flags = f" --bootstrap-seed {seed} --unit run" if unit == "run" else ""
    header = [
        "# genil-bench leaderboard",
        "",
        f"Regenerated by `python -m genil leaderboard --preset {preset} --results-dir {shlex.quote(str(results_dir))}{flags}` "
        "from the tidy tables; do not edit by hand.",
        "",
        f"- **unit**: {describe_unit(unit)}; methods on one demonstrator learn from identical demos"
        + (", **treating seeds as independent**." if unit == "run" else "; an imported demo set is one demonstrator."),
        "- **score**: demonstrator-normalised true return `(R - R_bad) / (R_good - R_bad)` with that unit's own "
        "demos (0 = the bad demo, 1 = the good demo), per run the mean over its PPO models (BC: one policy per run).",
        SCORE_NOTE[unit].format(n_resamples=N_RESAMPLES, seed=seed),
        "- **demonstrators × seeds**, **ICC** (the share of a run's score variance its demonstrator carries, "
        "one-way ANOVA) and **effective n** (runs / (1 + (seeds − 1) ICC): independent runs worth as much).",
        "- **IQM calibrated**: IQM over units of the second normalisation `(R - R_random) / (R_oracle - R_random)`, "
        "where `R_oracle` and `R_random` are the mean true returns of the task's (and demonstrator's) `oracle` (PPO on the true reward) and "
        "`random_reward` (PPO on an untrained reward net) calibration rows: 0 = what PPO makes of a reward that "
        "learned nothing, 1 = what it makes of the true reward, both through the same policy stage and config. "
        "The calibration rows are shown apart, never ranked or aggregated.",
        "- **IQM score (demonstrators)**: the interquartile mean over demonstrators of each demonstrator's mean "
        "score; for the `oracle` it says how far past the good demo a right reward takes this policy stage.",
        "- **episode length**: mean evaluation episode length; **collapsed**: runs whose policy scores below the "
        "bad demo (score < 0), of all runs; **PPO reward per step**: the median over runs of the mean reward per "
        "env step PPO trained on in the last fifth of its training, in PPO's units (after scaling; "
        f"{MISSING} for the true reward and BC). On a task that ends when the body falls (Hopper) a positive level "
        "pays PPO for staying up and a negative one for falling; the pair loss fixes it only with "
        "`snippets.termination = absorbing`.",
        "- **Spearman / Kendall**: learned vs true return on unseen trajectories, mean over runs; "
        "**partial Spearman (length)** controls for episode length. "
        f"{MISSING} for BC, which learns no reward.",
        "- **Spearman of length alone**: what ranking the same unseen trajectories by their episode length scores "
        "(the same for every method of a demonstrator; mean over the runs): where a better policy also survives "
        "longer (Hopper) a reward that only counts steps reaches it, so a Spearman is read against it; "
        f"{MISSING} where every episode has one length (HalfCheetah) or for BC.",
        "- **Spearman above good**: the same Spearman among the unseen trajectories whose true return exceeds "
        "the good demo's; **above good ranked above**: the fraction of them whose learned return exceeds the good "
        f"demo's; mean over the runs where defined, {MISSING} where none is (fewer than 3 such trajectories, "
        "none at all, or runs made before these metrics existed).",
        "",
    ]
    text = "\n".join(header) + "\n" + _preset_section(results_dir, preset, seed, unit)
    write_text(leaderboard_path(results_dir, preset), text)
    return text
