"""Table 1: true return of the learned policies, tasks × methods, as Markdown and LaTeX (booktabs).

Measured cells are the mean and sample std (ddof=1) over demonstrators of
``return_mean`` (each policy's mean true return over its evaluation
episodes), each demonstrator's value the mean over its seeds × PPO models,
with ``n`` the number of demonstrators (the independent unit; seeds on one
demonstrator share its demos); only finite values count (policies without
one are listed under the table), and a block below gives each cell's
demonstrators × seeds, intraclass correlation and effective n. The best mean
of each row is bold. The calibration rows (``oracle``, ``random_reward``) follow in
their own block, never among the methods, and a normalised-score table gives
per method the demonstrator-normalised score and the calibrated score
``(R - R_random) / (R_oracle - R_random)`` (mean over units). A reward-extrapolation block gives every task
with extrapolation rows (the Atari games too, whose policy stage needs a GPU) the unseen trajectories' Spearman,
plain and at a common length, over demonstrators. The paper's
published numbers follow in a separate, labelled table
(:mod:`paper_figures.literature`), never in a measured column.

The rows may come from several results folders (e.g. the MuJoCo runs from one, the Atari runs from another),
each task from one of them. Every task of the paper's Table 1 has a row: one without policy values says why in
its cells (:func:`marks`): its policy stage needs a GPU at the preset (Atari above ``smoke``, extrapolation rows
only), the preset has no demonstrators for it, or it was not run.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from genil.configuration.presets import defines
from genil.core.tasks import PAPER_TASKS, get_task
from genil.estimators.paired import demonstrator_means, nesting
from genil.infra.errors import DataError
from genil.infra.results import load_runs, table_path
from genil.infra.store import DEFAULT_RESULTS, write_text
from genil.methods.registry import CALIBRATION
from genil.views.reports import (
    MISSING,
    SCORE,
    calibrated_scores,
    markdown_table,
    order_methods,
    order_tasks,
    provenance,
    select,
    unit_columns,
    unit_means,
)
from paper_figures import literature
from paper_figures.style import method_label, task_label

METRIC = "return_mean"
NEEDS_GPU = "needs a GPU"
NO_DEMONSTRATORS = "no demonstrators"
NOT_RUN = "not run"
EXTRAPOLATION = {"spearman": "Spearman", "spearman_common_length": "Spearman, common length"}
"""The extrapolation metrics of Table 1's extrapolation block, with their labels."""
Cells = dict[str, dict[str, tuple[float, float, int | None]]]
"""``cells[task][method] == (mean, std, n)``; ``n`` is None for literature values."""


def finite_units(rows: pd.DataFrame) -> pd.DataFrame:
    """Per (task, method, demonstrator, seed): the mean of the finite ``value``s of tidy rows (runs with none left out)."""
    return unit_means(rows[np.isfinite(rows["value"].to_numpy(np.float64))])


def measured_cells(rows: pd.DataFrame) -> Cells:
    """Mean, sample std and count over demonstrators of the demonstrator means per (task, method) of tidy rows."""
    per_demonstrator = demonstrator_means(finite_units(rows))
    stats = per_demonstrator.groupby(["task", "method"])["value"].agg(["mean", "std", "count"])
    cells: Cells = {}
    for (task, method), r in stats.iterrows():
        cells.setdefault(task, {})[method] = (float(r["mean"]), float(r["std"]), int(r["count"]))
    return cells


def missing_values(rows: pd.DataFrame) -> list[str]:
    """One line per (task, method) with policies whose ``value`` is NaN or infinite: how many, which seeds."""
    bad = rows[~np.isfinite(rows["value"])]
    lines = []
    for (task, method), group in bad.groupby(["task", "method"]):
        total = int(((rows["task"] == task) & (rows["method"] == method)).sum())
        seeds = ", ".join(str(s) for s in sorted(set(group["seed"].astype(int))))
        lines.append(f"{task}/{method}: {len(group)} of {total} policies have no finite {METRIC} (seeds {seeds}); "
                     f"rerun them with `python -m genil run --task {task} --method {method} --seed S --stage policy`")
    return lines


def nesting_block(rows: pd.DataFrame, tasks: Sequence[str], methods: Sequence[str]) -> str:
    """Per task and method: demonstrators × seeds, the ICC of the runs' values and the effective n."""
    units = finite_units(rows)
    header = ["Task"] + [f"{method_label(m)} {c}" for m in methods for c in ("demonstrators × seeds", "ICC", "eff. n")]
    body = []
    for task in tasks:
        row = [task_label(task)]
        for method in methods:
            mine = units[(units["task"] == task) & (units["method"] == method)]
            cell = nesting(mine) if len(mine) else None
            row += ([f"{cell['demonstrators']} × {cell['seeds']}", number(cell["icc"], 2), number(cell["n_eff"], 1)]
                    if cell else [MISSING] * 3)
        body.append(row)
    return ("ICC: the share of a run's variance its demonstrator carries (one-way ANOVA; — with one seed per "
            "demonstrator); eff. n = runs / (1 + (seeds − 1) ICC).\n\n" + markdown_table(header, body))


def literature_cells() -> Cells:
    return {task: {m: (avg, std, None) for m, (avg, std) in row.items()} for task, row in literature.TABLE1.items()}


def number(value: float, decimals: int | None = None) -> str:
    """``decimals`` places (default: one like the paper for |x| >= 10, two below); NaN is a dash."""
    if not np.isfinite(value):
        return MISSING
    places = decimals if decimals is not None else (1 if abs(value) >= 10 else 2)
    return f"{value:.{places}f}"


def marks(runs: pd.DataFrame, preset: str, tasks: Sequence[str]) -> dict[str, str]:
    """``task -> why it has no policy values`` for each of ``tasks`` without ``return_mean`` rows in ``runs``:
    :data:`NEEDS_GPU` (its runs stopped at the extrapolation stage where the policy stage needs a GPU),
    :data:`NO_DEMONSTRATORS` (the preset defines none for it) or :data:`NOT_RUN`; tasks with policy rows are left
    out, and so is a task with runs but no policy rows that needs no GPU (its policy stage was not asked for)."""
    with_runs, with_policy = set(runs["task"]), set(runs.loc[runs["metric"] == METRIC, "task"])
    out = {}
    for task in tasks:
        if task in with_policy:
            continue
        if task in with_runs:
            if get_task(task).policy_needs_gpu(preset):
                out[task] = NEEDS_GPU
        else:
            out[task] = NOT_RUN if defines(preset, task) else NO_DEMONSTRATORS
    return out


def _row_cells(cells: Cells, task: str, methods: Sequence[str], with_n: bool, bold: bool = True,
               marked: dict[str, str] | None = None) -> list[tuple[str, bool]]:
    """(text, bold) per column of one task row: Avg, Std[, n] per method; bold marks the best Avg (if ``bold``).

    Literature cells (``n is None``) keep the paper's one decimal; measured ones get adaptive decimals. A task of
    ``marked`` reads its mark in every Avg.
    """
    if marked and task in marked:
        return [cell for _ in methods for cell in [(marked[task], False)] + [(MISSING, False)] * (2 if with_n else 1)]
    row = cells.get(task, {})
    means = [row[m][0] for m in methods if m in row]
    best = max(means) if means and bold else np.nan
    out: list[tuple[str, bool]] = []
    for method in methods:
        mean, std, n = row.get(method, (np.nan, np.nan, None))
        decimals = 1 if n is None else None
        out += [(number(mean, decimals), mean == best), (number(std, decimals), False)]
        if with_n:
            out.append((str(n) if n is not None else MISSING, False))
    return out


def markdown(cells: Cells, tasks: Sequence[str], methods: Sequence[str], with_n: bool, bold: bool = True,
             marked: dict[str, str] | None = None) -> str:
    header = ["Task"] + [f"{method_label(m)} {c}" for m in methods for c in (("Avg", "Std", "n") if with_n else ("Avg", "Std"))]
    rows = [[task_label(t)] + [f"**{text}**" if best else text
                               for text, best in _row_cells(cells, t, methods, with_n, bold, marked)]
            for t in tasks]
    return markdown_table(header, rows)


def latex(cells: Cells, tasks: Sequence[str], methods: Sequence[str], with_n: bool, comment: str,
          marked: dict[str, str] | None = None) -> str:
    """A booktabs ``tabular`` (no float, so it can be ``\\input`` into any table); a midrule between domains."""
    width = 3 if with_n else 2
    columns = "@{}l" + "r" * (width * len(methods)) + "@{}"
    groups = " & ".join(rf"\multicolumn{{{width}}}{{c}}{{\textbf{{{method_label(m)}}}}}" for m in methods)
    rules = " ".join(rf"\cmidrule(lr){{{2 + i * width}-{1 + (i + 1) * width}}}" for i in range(len(methods)))
    names = (r"Avg & Std & $n$" if with_n else "Avg & Std")
    lines = [f"% {comment}", rf"\begin{{tabular}}{{{columns}}}", r"\toprule",
             rf" & {groups} \\", rules, rf"\textbf{{Tasks}} & {' & '.join([names] * len(methods))} \\", r"\midrule"]
    for i, task in enumerate(tasks):
        if i and get_task(task).domain != get_task(tasks[i - 1]).domain:
            lines.append(r"\midrule")
        body = [rf"\textbf{{{text}}}" if bold else text
                for text, bold in _row_cells(cells, task, methods, with_n, marked=marked)]
        lines.append(f"{task_label(task)} & {' & '.join(body)} \\\\".replace(MISSING, "--"))
    lines += [r"\bottomrule", r"\end{tabular}", ""]
    return "\n".join(lines)


def calibration_block(cells: Cells, tasks: Sequence[str]) -> str:
    """The calibration rows' cells (mean, std, n of ``return_mean``), or a note saying there are none."""
    present = [m for m in CALIBRATION if any(m in cells.get(t, {}) for t in tasks)]
    text = ("Reference policies through the same policy stage and config, not methods: `oracle` is PPO on the true "
            "reward, `random_reward` PPO on an untrained reward net of the task's kind.\n\n")
    if not present:
        return text + (f"No calibration rows in this table (its runs were made before they existed, or they were not "
                       f"run): add them with `python -m genil grid --methods {' '.join(CALIBRATION)} ...`.\n")
    return text + markdown(cells, tasks, present, with_n=True, bold=False)


def normalised_block(runs: pd.DataFrame, tasks: Sequence[str], methods: Sequence[str]) -> str:
    """Per task and method: mean over units of the demonstrator-normalised and of the calibrated score."""
    units = unit_columns(runs)
    scores = runs[(runs["stage"] == "policy") & (runs["metric"] == SCORE)]
    per_unit = scores.groupby(["task", "method", *units], as_index=False)["value"].mean()
    per_unit = per_unit.merge(calibrated_scores(runs), on=["task", "method", *units], how="left")
    means = per_unit.groupby(["task", "method"])[["value", "calibrated"]].mean()
    header = ["Task"] + [f"{method_label(m)} {c}" for m in methods for c in ("score", "calibrated")]
    rows = []
    for task in tasks:
        row = [task_label(task)]
        for method in methods:
            value, calibrated = means.loc[(task, method)] if (task, method) in means.index else (np.nan, np.nan)
            row += [number(value, 2), number(calibrated, 2)]
        rows.append(row)
    return ("score: demonstrator-normalised `(R - R_bad) / (R_good - R_bad)`; calibrated: "
            "`(R - R_random) / (R_oracle - R_random)` with the task's mean calibration returns "
            f"({MISSING} without calibration rows); both the mean over units (seeds).\n\n" + markdown_table(header, rows))


def extrapolation_block(runs: pd.DataFrame, tasks: Sequence[str], methods: Sequence[str]) -> str:
    """Per task, metric of :data:`EXTRAPOLATION` and reward-learning method: mean ± sample std (n) over
    demonstrators of the extrapolation rows, each demonstrator's value the mean over its seeds."""
    rows = runs[(runs["stage"] == "extrapolation") & runs["metric"].isin(list(EXTRAPOLATION))]
    learners = [m for m in methods if m in set(rows["method"])]
    if not learners:
        return "No extrapolation rows in these results (`--stage extrapolation` or `--stage all` makes them).\n"
    header = ["Task", "Metric", *(method_label(m) for m in learners)]
    cells = {metric: measured_cells(rows[rows["metric"] == metric]) for metric in EXTRAPOLATION}
    body = [[task_label(task), label, *(_spread(cells[metric][task].get(m)) for m in learners)]
            for task in tasks for metric, label in EXTRAPOLATION.items() if task in cells[metric]]
    return ("Learned against true return over each demonstrator's unseen trajectories: mean ± sample std over "
            "demonstrators (n), each demonstrator's value the mean over its seeds; *common length* cuts every "
            "unseen trajectory to the shortest one's length, so neither a frame count nor a per-step level of the "
            "reward can carry the ranking (the primary metric where episodes end on failure).\n\n" + markdown_table(header, body))


def _spread(cell: tuple[float, float, int | None] | None) -> str:
    if cell is None:
        return MISSING
    mean, std, n = cell
    return f"{number(mean, 3)} ± {number(std, 3)} ({n})"


def _mark_notes(marked: dict[str, str], preset: str) -> list[str]:
    """One sentence per mark in use: the tasks that carry it and why."""
    notes = {NEEDS_GPU: f"at preset `{preset}` the policy stage (CNN PPO) needs a GPU, so only the extrapolation "
                        "stage ran here (Figure 3, the leaderboard, the reward-extrapolation block below)",
             NO_DEMONSTRATORS: f"preset `{preset}` has no demonstrators for it (`python -m genil config --preset "
                               f"{preset} --task T` says why)",
             NOT_RUN: "no runs in these results"}
    return [f"{', '.join(task_label(t) for t in marked if marked[t] == mark)}: {mark}: {why}."
            for mark, why in notes.items() if mark in marked.values()]


def _location_flags(results_dirs: Sequence[Path], preset: str, out_dir: Path) -> str:
    """The ``--results-dir`` and ``--out`` that regenerate a table written away from the default folders."""
    flags = "" if list(map(Path, results_dirs)) == [DEFAULT_RESULTS] else " --results-dir " + " ".join(map(str, results_dirs))
    return flags + ("" if Path(out_dir) == Path("paper_figures") / preset else f" --out {out_dir}")


def combined_runs(results_dirs: Sequence[Path], preset: str) -> pd.DataFrame:
    """The default-variant runs of ``preset`` from every folder of ``results_dirs``, one table; a task with runs in
    two of them is a :class:`DataError` (a row of the table comes from one run)."""
    tables, home = [], {}
    for results_dir in results_dirs:
        runs = load_runs(results_dir, preset)
        for task in sorted(runs["task"].unique()):
            if task in home:
                raise DataError(f"task {task!r} has runs in both {home[task]} and {results_dir}; a row of Table 1 "
                                "comes from one run: give the folders whose tasks do not overlap, or --tasks")
            home[task] = results_dir
        tables.append(runs)
    return pd.concat(tables, ignore_index=True)


def write(results_dirs: Path | Sequence[Path], preset: str, out_dir: Path, *, tasks: Sequence[str] | None = None,
          methods: Sequence[str] | None = None) -> list[Path]:
    """Write ``table1_<preset>.md``, ``table1_<preset>.tex`` and ``table1_literature.tex`` into ``out_dir``, from
    the runs of one results folder or several (each task from one)."""
    results_dirs = [results_dirs] if isinstance(results_dirs, (str, Path)) else list(results_dirs)
    runs = select(combined_runs(results_dirs, preset), what=f"results of preset {preset!r}", tasks=tasks)
    policy = runs[runs["metric"] == METRIC]
    marked = marks(runs, preset, list(tasks) if tasks else order_tasks({*runs["task"], *PAPER_TASKS}))
    if policy.empty and NEEDS_GPU not in marked.values():
        raise DataError(f"no {METRIC!r} rows for preset {preset!r} in {', '.join(map(str, results_dirs))}; policy "
                        "metrics need `--stage policy` or `--stage all`")
    task_list = order_tasks([*set(policy["task"]), *marked])
    shown = select(runs[runs["task"].isin(task_list)], what=f"results of preset {preset!r}", methods=methods)
    method_list = order_methods(set(shown["method"]) - set(CALIBRATION))
    rows = policy[policy["method"].isin(shown["method"])]
    measured = [t for t in task_list if t not in marked]
    cells = measured_cells(rows)
    missing = missing_values(rows)
    for line in missing:
        print(f"table1: {line}", file=sys.stderr)
    all_cells = measured_cells(runs[runs["metric"] == METRIC])
    counted = pd.concat([rows, shown[shown["task"].isin(list(marked))]])
    source = "; ".join(f"`{table_path(d, preset)}`" for d in results_dirs) + f" ({provenance(counted)})"
    mark_notes = _mark_notes(marked, preset)
    lit_methods = order_methods(m for row in literature.TABLE1.values() for m in row)
    lit_tasks = order_tasks(literature.TABLE1)
    text = "\n".join([
        f"# Table 1: policy performance (preset `{preset}`)",
        "",
        "True return of PPO policies trained on each learned reward (BC: the cloned policy): mean and sample std "
        "over demonstrators, each demonstrator's value the mean over its seeds × PPO models; n = number of "
        "demonstrators (the independent unit); best mean per task in bold.",
        f"Measured from {source}. Regenerate with `python -m paper_figures table1 --preset {preset}"
        f"{_location_flags(results_dirs, preset, out_dir)}`.",
        "",
        markdown(cells, task_list, method_list, with_n=True, marked=marked),
        *([" ".join(mark_notes), ""] if mark_notes else []),
        *([f"Not counted in n (no finite value): {'; '.join(missing)}.", ""] if missing else []),
        "## Units per cell",
        "",
        nesting_block(rows, measured, method_list),
        "## Calibration (not ranked)",
        "",
        calibration_block(all_cells, measured),
        "## Normalised scores",
        "",
        normalised_block(runs, measured, method_list),
        "## Reward extrapolation (unseen trajectories)",
        "",
        extrapolation_block(runs, task_list, method_list),
        "## Published numbers (literature values, not measured here)",
        "",
        f"{literature.SOURCE}.",
        "",
        markdown(literature_cells(), lit_tasks, lit_methods, with_n=False),
    ])
    out_dir = Path(out_dir)
    paths = [
        write_text(out_dir / f"table1_{preset}.md", text),
        write_text(out_dir / f"table1_{preset}.tex",
                   latex(cells, task_list, method_list, True, f"Table 1, measured, preset {preset}; {source}",
                         marked)),
        write_text(out_dir / "table1_literature.tex",
                   latex(literature_cells(), lit_tasks, lit_methods, False, f"LITERATURE VALUES, not measured: {literature.SOURCE}")),
    ]
    return paths
