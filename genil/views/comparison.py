"""The exploratory two-method comparison report: ``python -m genil compare --a A --b B``.

Per task and aggregate, paired over demonstrators (:func:`genil.estimators.paired.compare_paired`), or at seed
level (:func:`genil.estimators.significance.compare_by_task`, each row's bootstrap seeded from ``(seed, task)``),
written as ``compare_<a>_vs_<b>[_<metric>].md`` and its CSV. The pre-specified analysis is
:mod:`genil.views.analysis_plan`.
"""

from __future__ import annotations

import shlex
from pathlib import Path

import pandas as pd

from genil.estimators.paired import MIN_DEMONSTRATORS, compare_paired
from genil.estimators.significance import AGGREGATE, compare_by_task
from genil.infra.errors import DataError
from genil.infra.results import table_path
from genil.infra.store import write_texts
from genil.views.paired_report import METHOD_NOTE, MIXED_NOTE, mixed_table, primary_table, reading_notes
from genil.views.reports import (
    CONFIDENCE,
    N_RESAMPLES,
    SCORE,
    UNITS,
    ci_text,
    comparison_rows,
    describe_unit,
    fmt,
    markdown_table,
    models_text,
    provenance,
    unit_means,
)


def comparison_paths(results_dir: Path, preset: str, a: str, b: str, metric: str = SCORE) -> tuple[Path, Path]:
    """``compare_<a>_vs_<b>[_<metric>].md`` and ``.csv`` under ``results_dir/<preset>/``."""
    suffix = "" if metric == SCORE else f"_{metric}"
    stem = table_path(results_dir, preset, f"compare_{a}_vs_{b}{suffix}")
    return stem.with_suffix(".md"), stem.with_suffix(".csv")


def _seed_level(chosen: pd.DataFrame, common: list[str], a: str, b: str, seed: int) -> tuple[pd.DataFrame, list[str]]:
    """The seed-level analysis (every run an independent sample): result rows and the report's lines."""
    result = compare_by_task(unit_means(chosen), a=a, b=b, seed=seed, n_resamples=N_RESAMPLES, confidence=CONFIDENCE)
    result = result.set_index("task").loc[[*common, AGGREGATE]].reset_index()  # registry order, aggregate last

    def line(r) -> list[str]:  # r: one itertuples() row of the comparison
        return [f"`{r.task}`", str(int(r.n_a)), str(int(r.n_b)), fmt(r.mean_a, 3), fmt(r.mean_b, 3),
                fmt(r.mean_diff, 3), ci_text(r.diff_ci_low, r.diff_ci_high), fmt(r.welch_p, 3), fmt(r.mannwhitney_p, 3), fmt(r.p_holm, 3),
                fmt(r.cohens_d), fmt(r.cliffs_delta), fmt(r.prob_improvement), r.verdict]

    header = ["task", f"units {a}", f"units {b}", f"mean {a}", f"mean {b}", "diff", "95% CI of diff", "Welch p",
              "Mann–Whitney p", "Holm p", "Cohen's d", "Cliff's δ", f"P({a} > {b})", "verdict"]
    lines = [
        f"- unit: {describe_unit('run')}, **treating seeds as independent** (seeds on one demonstrator share its "
        "demos, so where the demonstrator carries variance these intervals are too narrow and the error rates are "
        "not what they say); diff = mean(a) − mean(b), 95% percentile bootstrap CI "
        f"({N_RESAMPLES} resamples, seed {seed}); Welch's t and Mann–Whitney U two-sided; "
        "Holm correction across the task rows; P(a > b) = probability of improvement.",
        f"- **{AGGREGATE}** row: each task's units standardised by that task's pooled mean and SD, then pooled; "
        "its means and diff are in SD units and its CI is stratified by task.",
        "",
        markdown_table(header, [line(r) for r in result.itertuples()], "l" + "r" * 12 + "l"),
    ]
    return result, lines


def _by_demonstrator(chosen: pd.DataFrame, common: list[str], a: str, b: str) -> tuple[pd.DataFrame, list[str]]:
    """The paired analysis over demonstrators: result rows and the report's lines."""
    result = compare_paired(unit_means(chosen), a=a, b=b, tasks=common)
    lines = [
        f"- unit: {describe_unit('demonstrator')}; " + METHOD_NOTE.format(min_demonstrators=MIN_DEMONSTRATORS),
        f"- **{AGGREGATE}** row: every (task, demonstrator) difference divided by the SD of that task's units "
        "(both methods), pooled over tasks; paired t over them.",
        "",
        primary_table(result, a, b),
        MIXED_NOTE,
        "",
        mixed_table(result),
    ]
    return result, lines


def write_comparison(results_dir: Path, preset: str, a: str, b: str, *, metric: str = SCORE, seed: int = 0,
                     unit: str = "demonstrator") -> str:
    """Compare methods ``a`` and ``b`` on ``metric`` per task and across tasks; returns the Markdown.

    ``unit="demonstrator"`` (default): the paired analysis over demonstrators
    (:func:`genil.estimators.paired.compare_paired`); ``unit="run"``: the seed-level
    analysis (:func:`genil.estimators.significance.compare_by_task`), labelled as
    treating seeds as independent; ``seed`` seeds its bootstraps. Writes the
    Markdown report and the numbers as a CSV (one row per task plus the
    ``aggregate`` row, plus preset and metric). Either is exploratory: the
    pre-specified analysis is :mod:`genil.views.analysis_plan`. What is left out is
    named (see :func:`comparison_rows`).
    """
    if unit not in UNITS:
        raise DataError(f"unknown unit {unit!r}; choose one of: {', '.join(UNITS)}")
    chosen, common, notes = comparison_rows(results_dir, preset, a, b, metric)
    if unit == "run":
        result, lines = _seed_level(chosen, common, a, b, seed)
        result["bootstrap_seed"] = seed
    else:
        result, lines = _by_demonstrator(chosen, common, a, b)
    result.insert(0, "preset", preset)
    result.insert(1, "metric", metric)
    md_path, csv_path = comparison_paths(results_dir, preset, a, b, metric)
    flags = f" --bootstrap-seed {seed} --unit run" if unit == "run" else ""
    text = "\n".join([
        f"# `{a}` vs `{b}` on `{metric}` (preset `{preset}`)",
        "",
        f"Regenerated by `python -m genil compare --a {a} --b {b} --metric {metric} --preset {preset} "
        f"--results-dir {shlex.quote(str(results_dir))}{flags}`; numbers also in `{csv_path.name}`. **Exploratory**: the "
        "pre-specified analysis is `python -m genil compare --plan` (see docs/statistics.md).",
        "",
        f"- made from: `{table_path(results_dir, preset)}`; {provenance(chosen)}; "
        f"a run's value is the mean over its {models_text(chosen)} evaluated policies",
        *lines,
        *[f"- {note}" for note in [*reading_notes(results_dir, preset, a, chosen, {t: sorted(set(
            chosen.loc[chosen["task"] == t, "demonstrator"].astype(int))) for t in common}), *notes]],
        "",
    ])
    write_texts({md_path: text, csv_path: result.to_csv(index=False)})
    return text
