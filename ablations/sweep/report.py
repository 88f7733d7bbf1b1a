"""What a sweep writes: the tidy trial table, the Markdown summary and the parameter-importance figure."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import pandas as pd
from optuna.trial import FrozenTrial, TrialState

from ablations.sweep.heldout import HELDOUT_SEED_BASE, format_value, seed_range
from ablations.sweep.objective import OBJECTIVE_SPECS, SweepContext
from ablations.sweep.space import PARAMETERS, format_params
from genil.infra.studies import optuna_experimental

TRIALS_FILE = "sweep_trials.parquet"
TRIAL_COLUMNS = (
    "preset", "task", "study", "objective", "trial", "state", "value",
    *(f"param_{name}" for name in PARAMETERS),
    "seeds", "seeds_run", "elapsed_s", "overrides", "note", "datetime_start",
)
TRIAL_KEY = ("preset", "study", "trial")


def _notes(trials: Sequence[FrozenTrial]) -> dict[int, str]:
    """Why each trial ended as it did: surplus, pruned or failed, stale and run again, or a re-run."""
    with optuna_experimental():
        history = {t.number: optuna.storages.RetryHeartbeatStaleTrialCallback.retry_history(t) for t in trials}
    rerun_as = {h[-1]: number for number, h in history.items() if h}
    interrupted = {t.number for t in trials if t.state == TrialState.FAIL
                   and t.user_attrs.get("fail_reason", "").startswith("KeyboardInterrupt")}
    notes = {}
    for t in trials:
        # A re-run inherits its original's user attributes: its fail_reason is not its own.
        parts = [t.user_attrs.get("pruned_reason") or (t.user_attrs.get("fail_reason") if t.state == TrialState.FAIL
                                                       else "") or ""]
        if t.state == TrialState.FAIL and t.user_attrs.get("surplus"):
            parts = ["surplus: the trial limit was reached by other workers; never run"]
        if t.number in rerun_as:
            why = "interrupted" if t.number in interrupted else "stale: its worker stopped beating (killed?)"
            parts.append(f"{why}; run again as trial {rerun_as[t.number]}")
        if history[t.number]:
            original = history[t.number][-1]
            parts.append(f"re-run of {'interrupted' if original in interrupted else 'stale'} trial {original}")
        notes[t.number] = "; ".join(p for p in parts if p)
    return notes


def trial_rows(study: optuna.Study, ctx: SweepContext) -> pd.DataFrame:
    """The tidy trial table of one study: one row per trial."""
    trials = study.get_trials(deepcopy=False)
    notes = _notes(trials)
    rows = []
    for t in trials:
        elapsed = t.user_attrs.get("elapsed_s")
        if elapsed is None and t.datetime_start and t.datetime_complete:
            elapsed = (t.datetime_complete - t.datetime_start).total_seconds()
        rows.append({
            "preset": ctx.preset, "task": ctx.task, "study": study.study_name, "objective": ctx.objective,
            "trial": t.number, "state": t.state.name, "value": np.nan if t.value is None else float(t.value),
            **{f"param_{name}": float(t.params[name]) if name in t.params else np.nan for name in PARAMETERS},
            "seeds": ",".join(str(s) for s in t.user_attrs.get("seeds", [])),
            "seeds_run": len(t.intermediate_values),
            "elapsed_s": np.nan if elapsed is None else float(elapsed),
            "overrides": ",".join(t.user_attrs.get("overrides", [])),
            "note": notes[t.number],
            "datetime_start": "" if t.datetime_start is None else t.datetime_start.isoformat(timespec="seconds"),
        })
    return pd.DataFrame(rows, columns=list(TRIAL_COLUMNS))


def write_trial_table(results_dir: Path, preset: str, frames: Sequence[pd.DataFrame]) -> Path:
    from genil.infra.results import upsert

    path = Path(results_dir) / preset / TRIALS_FILE
    frames = [f for f in frames if not f.empty]
    if frames:
        upsert(path, pd.concat(frames, ignore_index=True), TRIAL_KEY, TRIAL_COLUMNS)
    return path


def importances(study: optuna.Study) -> tuple[dict[str, float] | None, str]:
    """Normalised parameter importances: fANOVA when scikit-learn is installed, else PED-ANOVA."""
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if len(complete) < 2:
        return None, f"needs >= 2 complete trials, has {len(complete)}"
    try:
        import sklearn  # noqa: F401

        evaluator, name = optuna.importance.FanovaImportanceEvaluator(seed=0), "fANOVA"
    except ImportError:
        evaluator, name = optuna.importance.PedAnovaImportanceEvaluator(), "PED-ANOVA"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            values = optuna.importance.get_param_importances(study, evaluator=evaluator)
    except (RuntimeError, ValueError, ZeroDivisionError) as error:
        return None, f"{name} failed: {error}"
    return {k: float(v) for k, v in values.items()}, name


@dataclass
class TaskSummary:
    task: str
    study: str
    counts: dict[str, int]
    best_trial: int | None
    best_value: float | None
    best_params: dict[str, Any]
    heldout: dict | None
    importance: dict[str, float] | None
    importance_method: str
    seeds: tuple[int, ...] = ()


def summarise_study(study: optuna.Study, ctx: SweepContext) -> TaskSummary:
    trials = study.get_trials(deepcopy=False)
    counts = {s.name: sum(t.state == s for t in trials) for s in (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL,
                                                                    TrialState.RUNNING)}
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    best = study.best_trial if complete else None
    importance, method = importances(study)
    return TaskSummary(ctx.task, study.study_name, counts, None if best is None else best.number,
                       None if best is None else best.value, {} if best is None else dict(best.params),
                       study.user_attrs.get("heldout"), importance, method, tuple(ctx.seeds))


def summary_markdown(summaries: Sequence[TaskSummary], objective: str, preset: str) -> str:
    lines = [
        f"# GenIL hyper-parameter sweep: objective `{objective}`, preset `{preset}`",
        "",
        f"Objective: {OBJECTIVE_SPECS[objective].description} (higher is better).",
        f"*Tuned* is the best trial's mean over the trial seeds (optimistically biased: it is the maximum over "
        f"trials). *Expected* is that configuration re-run on fresh seeds (from {HELDOUT_SEED_BASE} on) that no "
        "trial used: report this one. *Default* is the preset's own configuration on the same fresh seeds.",
        "",
        "| task | trials (complete / pruned / failed) | best trial | tuned (trial seeds) | expected (held-out mean ± sd) "
        "| default (held-out) | best configuration |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for s in summaries:
        h = s.heldout if s.heldout and s.heldout.get("trial") == s.best_trial else None
        if h:
            failed = f", {h['best_failed']} failed" if h["best_failed"] else ""
            expected = (f"{format_value(h['best_mean'])} ± {format_value(h['best_std'])} "
                        f"(seeds {seed_range(h['seeds'])}{failed})")
            default = f"{format_value(h['default_mean'])} ± {format_value(h['default_std'])}"
        else:
            expected = default = "not run"
        counts = f"{s.counts['COMPLETE']} / {s.counts['PRUNED']} / {s.counts['FAIL']}"
        if s.counts["RUNNING"]:
            counts += f" ({s.counts['RUNNING']} running)"
        tuned = f"{format_value(s.best_value)} (seeds {seed_range(s.seeds)})" if s.seeds else format_value(s.best_value)
        lines.append(f"| {s.task} | {counts} | {s.best_trial if s.best_trial is not None else 'none'} | "
                     f"{tuned} | {expected} | {default} | {format_params(s.best_params) or '-'} |")
    lines += ["", "## Parameter importance", ""]
    methods = sorted({s.importance_method for s in summaries if s.importance})
    params = [p for p in PARAMETERS if any(s.importance and p in s.importance for s in summaries)]
    if params:
        lines += [f"Normalised per task ({', '.join(methods)} over the complete trials; sums to 1).", "",
                  "| parameter | " + " | ".join(s.task for s in summaries) + " |",
                  "| --- |" + " --- |" * len(summaries)]
        for p in params:
            cells = [format_value(s.importance.get(p)) if s.importance else "n/a" for s in summaries]
            lines.append(f"| {p} | " + " | ".join(cells) + " |")
    for s in summaries:
        if not s.importance:
            lines.append(f"\n{s.task}: importance not available ({s.importance_method}).")
    return "\n".join(lines) + "\n"


def importance_figure(summaries: Sequence[TaskSummary], path: Path, objective: str, preset: str) -> Path | None:
    from genil.infra.store import atomic_write

    with_data = [s for s in summaries if s.importance]
    if not with_data:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    params = [p for p in PARAMETERS if any(p in s.importance for s in with_data)]
    fig, ax = plt.subplots(figsize=(6.5, 0.6 + 0.45 * len(params) * max(1, len(with_data)) / 2 + 0.8))
    height = 0.8 / len(with_data)
    y = np.arange(len(params))
    for i, s in enumerate(with_data):
        ax.barh(y + i * height - 0.4 + height / 2, [s.importance.get(p, 0.0) for p in params], height,
                label=f"{s.task} ({s.importance_method})")
    ax.set_yticks(y, params)
    ax.invert_yaxis()
    ax.set_xlabel("normalised importance")
    ax.set_title(f"GenIL sweep importances — {objective}, preset {preset}")
    ax.legend(fontsize="small")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120))
    plt.close(fig)
    return path


def write_summary(results_dir: Path, preset: str, objective: str,
                  summaries: Sequence[TaskSummary]) -> tuple[str, Path, Path | None]:
    from genil.infra.store import write_text

    directory = Path(results_dir) / preset
    text = summary_markdown(summaries, objective, preset)
    figure = importance_figure(summaries, directory / f"sweep_importance_{objective}.png", objective, preset)
    if figure is not None:
        text += f"\n![importances]({figure.name})\n"
    path = write_text(directory / f"sweep_summary_{objective}.md", text)
    return text, path, figure
