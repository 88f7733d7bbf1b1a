"""``python -m ablations.sweep``: Optuna studies over GenIL's genetic hyper-parameters, one per task.

Usage::

    python -m ablations.sweep [run] --task halfcheetah --preset smoke --trials 6
    python -m ablations.sweep summary --task halfcheetah --preset smoke

Modules: :mod:`~ablations.sweep.space` (the search space),
:mod:`~ablations.sweep.objective` (one trial), :mod:`~ablations.sweep.study`
(sampler, pruner, opening a study), :mod:`~ablations.sweep.workers` (a
worker's loop), :mod:`~ablations.sweep.heldout` (the held-out check),
:mod:`~ablations.sweep.report` (trial table, summary, figure) and
:mod:`~ablations.sweep.cli`. The names below are importable from
``ablations.sweep`` itself.

**Search space.** Declared once, rl-zoo style: :data:`PARAMETERS` holds the
ranges, :func:`sample_genil_params` draws them from a trial and
:func:`params_to_overrides` turns them into ``section.field=value`` config
overrides. Searched by default: ``n_offspring`` (K, 2-48), ``n_ranks`` (R,
2-10), ``crossover_step`` (1-50, log scale) and ``p_mutation`` (0-0.3); on
request (``--params`` or a ``--space`` range): ``p_crossover`` (0.5-1) and
``snippet_length`` (snippets ``L/3``..``L`` steps, the paper's 100-300 ratio).
``--space NAME=LOW:HIGH`` changes a range. Each trial's real overrides, seeds
and variant name are stored as trial user attributes.

**Objectives.** ``extrapolation`` (default, cheap): held-out Spearman of
learned vs true return on the unseen trajectories. ``policy`` (expensive):
mean normalised true score of the PPO models trained on the learned reward.
Every trial runs seeds ``0..S-1`` (``--seeds S``, default 3; the same seeds
for every trial, so configurations are compared on common random numbers)
and reports the running mean after each seed, so the median pruner can stop
a hopeless trial. A NaN objective, or a configuration GenIL rejects (e.g. a
GA that cannot fill its selection intervals), makes a *pruned* trial with a
``pruned_reason`` attribute, not a crash.

**Reproducibility.** The sampler (:class:`TrialSeededSampler`) is TPE,
seeded anew for every trial from (``--sampler-seed``, task, trial number):
one worker replays the same study exactly; several workers never share a
random stream (no duplicate trials).

**Storage and workers.** Default: embedded SQLite
``<results-dir>/<preset>/sweeps.db``. ``--storage`` takes any RDB URL
(``postgresql://...``, ``mysql://...``) or ``journal:path``, so any number of
workers on any machines share a study (``--study-name``; existing studies
are loaded). Trials run through ``Study.optimize``. The ``--trials N`` limit
counts COMPLETE + PRUNED trials and holds across workers: Optuna's
``MaxTrialsCallback`` stops a worker once finished and running trials fill
the N slots, a trial that still lost the race for the last slot is marked
FAIL with ``surplus=True`` (never run), and a worker whose last slots are
taken waits for the other workers' running trials, so that it can take over
a slot if one of them dies. A running trial beats every ``--heartbeat``
seconds: on an RDB through Optuna's own heartbeat (``RDBStorage`` with
``heartbeat_interval`` and ``grace_period``, in whole seconds, and
``fail_stale_trials``), on a journal by the worker itself (a counter in the
trial's ``heartbeat`` user attribute; Optuna 5.1's journal backend has no
heartbeat). Any live worker fails a trial that missed four heartbeats and
queues its parameters again (``RetryHeartbeatStaleTrialCallback``), so a
killed worker loses only its running trial's progress and a restarted one
continues the study; the trial table's ``note`` names both trials.

**Outputs.** Runs go through :func:`genil.runs.runner.execute` with variant
``sweep:<overrides>`` and results directory ``<results-dir>/sweeps``, so their
rows land in ``<results-dir>/sweeps/<preset>/runs.parquet`` and never mix with
the main table. The tidy trial table is
``<results-dir>/<preset>/sweep_trials.parquet`` (+ ``.csv``), one row per
(study, trial); the summary ``sweep_summary_<objective>.md`` and the figure
``sweep_importance_<objective>.png`` sit beside it.

**Held-out check.** When a task's study is complete, its best trial's
configuration (and, for reference, the preset's default one) is re-run on
``--heldout-seeds`` fresh seeds 1000, 1001, ... that no trial used; the
summary reports that figure as the expected performance, beside the tuned
(optimistically biased) study value.
"""

from ablations.sweep.cli import DEFAULT_STUDY_NAME, build_parser, default_storage, main, study_name_for, sweep
from ablations.sweep.heldout import DEFAULT_HELDOUT_SEEDS, HELDOUT_SEED_BASE, heldout_check, heldout_seeds
from ablations.sweep.objective import (
    METHOD,
    OBJECTIVES,
    Evaluator,
    SurplusTrial,
    SweepContext,
    TrialObjective,
    evaluate_trial,
    make_evaluator,
    objective_value,
)
from ablations.sweep.report import (
    TRIAL_COLUMNS,
    TRIAL_KEY,
    TRIALS_FILE,
    TaskSummary,
    importance_figure,
    importances,
    summarise_study,
    summary_markdown,
    trial_rows,
    write_summary,
    write_trial_table,
)
from ablations.sweep.space import (
    ALIASES,
    DEFAULT_PARAMS,
    PARAMETERS,
    Param,
    format_params,
    params_to_overrides,
    parse_space,
    sample_genil_params,
    space_to_dict,
    variant_name,
)
from ablations.sweep.study import (
    STUDY_ATTR,
    TrialSeededSampler,
    context_from_study,
    make_pruner,
    make_sampler,
    open_sweep_study,
)
from ablations.sweep.workers import WorkerReport, run_worker, stale_retry

__all__ = [
    "ALIASES", "DEFAULT_HELDOUT_SEEDS", "DEFAULT_PARAMS", "DEFAULT_STUDY_NAME", "HELDOUT_SEED_BASE", "METHOD",
    "OBJECTIVES", "PARAMETERS", "STUDY_ATTR", "TRIALS_FILE", "TRIAL_COLUMNS", "TRIAL_KEY", "Evaluator", "Param",
    "SurplusTrial", "SweepContext", "TaskSummary", "TrialObjective", "TrialSeededSampler", "WorkerReport",
    "build_parser", "context_from_study", "default_storage", "evaluate_trial", "format_params", "heldout_check",
    "heldout_seeds", "importance_figure", "importances", "main", "make_evaluator", "make_pruner", "make_sampler",
    "objective_value", "open_sweep_study", "params_to_overrides", "parse_space", "run_worker", "sample_genil_params",
    "space_to_dict", "stale_retry", "study_name_for", "summarise_study", "summary_markdown", "sweep", "trial_rows",
    "variant_name", "write_summary", "write_trial_table",
]
