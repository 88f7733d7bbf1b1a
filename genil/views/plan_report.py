"""The one report of a pre-specified analysis plan (:mod:`genil.views.analysis_plan`): ``compare --plan``.

It reads the plan's complete cells only (a task where some but not all of its planned demonstrators have rows of
both arms is left out and named in the notes), runs the plan's paired tests over demonstrators with its Holm
family and margins, and writes ``analysis_<name>.md`` and its CSV together.
"""

from __future__ import annotations

import shlex
from pathlib import Path

import numpy as np
import pandas as pd

from genil.estimators.paired import compare_paired, paired_verdict
from genil.estimators.significance import AGGREGATE, holm_correct
from genil.infra.errors import DataError
from genil.infra.results import DEMONSTRATORS_FILE, read_table, table_path
from genil.infra.store import write_texts
from genil.views.analysis_plan import GOOD_DEMO, AnalysisPlan, Comparison
from genil.views.paired_report import METHOD_NOTE, MIXED_NOTE, mixed_table, primary_table, reading_notes
from genil.views.reports import comparison_rows, describe_unit, models_text, provenance, unit_means
from genil.views.task_scale import CALIBRATED, SOURCE, calibrate, task_scales


def _complete_tasks(rows: pd.DataFrame, plan: AnalysisPlan, methods: tuple[str, str]) -> tuple[pd.DataFrame, list[str]]:
    """``rows`` without the tasks whose planned demonstrators are only partly covered by both methods; notes."""
    keep, notes = [], []
    for task, mine in rows.groupby("task", sort=False):
        planned = set(plan.demonstrators_of(str(task)))
        covered = set.intersection(*(set(mine.loc[mine["method"] == m, "demonstrator"].astype(int)) for m in methods))
        if planned <= covered:
            keep.append(mine)
        else:
            notes.append(f"{task} left out until its cells are complete: {len(planned & covered)} of its {len(planned)} "
                         f"planned demonstrators have rows of both `{methods[0]}` and `{methods[1]}`")
    if not keep:
        raise DataError(f"no task has rows of both `{methods[0]}` and `{methods[1]}` on all its planned demonstrators "
                        f"({'; '.join(notes)}); run the missing cells first")
    return pd.concat(keep, ignore_index=True), notes


def _arms(plan: AnalysisPlan, comparison: Comparison, metric: str, results_dir: Path) -> tuple[pd.DataFrame, list[str]]:
    """The rows of ``metric`` of the plan's method and of the comparison's arm (good demo: one per run of the
    method, at the good demo's value on its demonstrator), on :data:`CALIBRATED` still the uncalibrated
    returns; notes on what was left out."""
    against = plan.method if comparison.against == GOOD_DEMO else comparison.against
    # A planned task where an arm has no rows yet is left out like an incomplete one.
    chosen, common, notes = comparison_rows(results_dir, plan.preset, plan.method, against,
                                            SOURCE if metric == CALIBRATED else metric, tasks=plan.tasks,
                                            demonstrators=dict(plan.demonstrators), variant_b=comparison.variant)
    notes = [n for n in notes if not n.startswith("skipped")]
    notes += [f"{task} left out until its cells are complete: no rows of both `{plan.method}` and `{comparison.arm}`"
              for task in plan.tasks if task not in common]
    if comparison.against == GOOD_DEMO:
        chosen = pd.concat([chosen, _good_demo_rows(chosen, metric, results_dir, plan.preset)], ignore_index=True)
    return chosen, notes


def _good_demo_rows(chosen: pd.DataFrame, metric: str, results_dir: Path, preset: str) -> pd.DataFrame:
    """One row per row of ``chosen`` (the method's), at its demonstrator's good demo: 1 on ``normalized_score``,
    else the good demo's true return from the demonstrators table."""
    good = chosen.assign(method=GOOD_DEMO, config_hash=GOOD_DEMO, value=1.0)
    if metric == "normalized_score":
        return good
    recorded = read_table(table_path(results_dir, preset, DEMONSTRATORS_FILE),
                          ("task", "demonstrator", "role", "true_return"))
    recorded = recorded[recorded["role"] == "good"].set_index(["task", "demonstrator"])["true_return"]
    pairs = list(zip(good["task"], good["demonstrator"].astype(int), strict=True))
    missing = sorted({f"{t} {d}" for t, d in pairs if (t, d) not in recorded.index})
    if missing:
        raise DataError(f"the demonstrators table has no good demo of {', '.join(missing)}; record the "
                        "demonstrators with `python -m genil demos` into this results folder")
    return good.assign(value=[float(recorded.loc[pair]) for pair in pairs])


def _plan_rows(plan: AnalysisPlan, results_dir: Path) -> tuple[pd.DataFrame, list[str], list[pd.DataFrame]]:
    """Every (comparison, metric, task) row of the plan, Holm per the plan's family; notes; the rows used."""
    results, notes, used = [], [], []
    for comparison in plan.comparisons:
        other = comparison.arm
        for metric in comparison.metrics:
            try:
                chosen, extra = _arms(plan, comparison, metric, results_dir)
                chosen, incomplete = _complete_tasks(chosen, plan, (plan.method, other))
                if metric == CALIBRATED:  # on the complete tasks only: an interim task may lack its calibration
                    chosen = calibrate(chosen, task_scales(results_dir, plan.preset, {
                        t: plan.demonstrators_of(t) for t in dict.fromkeys(chosen["task"])}))
            except DataError as error:
                raise DataError(f"plan {plan.path} ({other} / {metric}): {error} (the plan file says how)") from None
            result = compare_paired(unit_means(chosen), a=plan.method, b=other, alpha=plan.alpha,
                                    margin=plan.margin(metric), min_demonstrators=plan.min_demonstrators,
                                    tasks=[t for t in plan.tasks if t in set(chosen["task"])])
            result.insert(0, "metric", metric)
            results.append(result[result["task"] != AGGREGATE])
            notes += [f"{other} / {metric}: {n}" for n in [*extra, *incomplete]]
            used.append(chosen)
    table = pd.concat(results, ignore_index=True)
    if plan.family == "plan":
        tested = table["n_demonstrators"] >= plan.min_demonstrators
        for key in ("p", "tost_p"):
            table[f"{key}_holm"] = holm_correct(table[key].where(tested, np.nan).to_numpy(np.float64))
        table["verdict"] = [paired_verdict(r, alpha=plan.alpha, min_demonstrators=plan.min_demonstrators,
                                           name_a=plan.method, name_b=r["method_b"]) for r in table.to_dict("records")]
    return table, notes, used


def write_plan_report(plan: AnalysisPlan, results_dir: Path) -> str:
    """Run ``plan`` on the tables under ``results_dir``; write its report (and a CSV beside it); return the Markdown."""
    table, notes, used = _plan_rows(plan, results_dir)
    rows = pd.concat(used, ignore_index=True)
    shown = table.rename(columns={"method_b": "against"})
    against = ", ".join(f"`{c.arm}` ({', '.join(c.metrics)})" for c in plan.comparisons)
    margins = ", ".join(f"`{m}` ±{v:g}" for m, v in plan.margins) or "none"
    family = ("across the tasks of each comparison and metric" if plan.family == "tasks"
              else "across every test of the plan")
    md_path = table_path(results_dir, plan.preset, plan.report.removesuffix(".md")).with_suffix(".md")
    csv_path = md_path.with_suffix(".csv")
    text = "\n".join([
        f"# Pre-specified analysis `{plan.name}` (preset `{plan.preset}`)",
        "",
        f"Regenerated by `python -m genil compare --plan {shlex.quote(str(plan.path))} --results-dir {shlex.quote(str(results_dir))}`; numbers also in "
        f"`{csv_path.name}`. This is the plan's analysis, nothing else: other comparisons are exploratory.",
        *([f"\n{plan.description}"] if plan.description else []),
        "",
        f"- plan: `{plan.method}` against {against}; "
        f"tasks {', '.join(plan.tasks)}; demonstrators {plan.demonstrators_text}; test {plan.test} over "
        f"demonstrators (Wilcoxon signed-rank beside it); alpha {plan.alpha:g}; Holm {family}; equivalence "
        f"margins (TOST) {margins}; a verdict needs ≥ {plan.min_demonstrators} demonstrators",
        f"- made from: `{table_path(results_dir, plan.preset)}`; {provenance(rows)}; a run's value is the mean over "
        f"its {models_text(*used)} evaluated policies",
        f"- unit: {describe_unit('demonstrator')}; " + METHOD_NOTE.format(min_demonstrators=plan.min_demonstrators),
        *[f"- {note}" for note in [*reading_notes(results_dir, plan.preset, plan.method, rows,
                                                    {t: plan.demonstrators_of(t) for t in plan.tasks}), *notes]],
        "",
        primary_table(shown, plan.method, "other", first=["against", "metric"]),
        MIXED_NOTE,
        "",
        mixed_table(shown, first=["against", "metric"]),
    ])
    write_texts({md_path: text, csv_path: table.to_csv(index=False)})
    return text
