"""The run grid: many (task, method, demonstrator, seed) runs, locally in parallel or on many machines.

Locally, ``run_grid`` first makes every demo set the grid needs (each
demonstrator once, in ``jobs`` processes), then runs the cells in
``jobs`` worker processes (forkserver; one torch thread each unless told
otherwise). A failed cell does not stop the others; the failures are
reported together at the end.

Across machines, ``run_grid_distributed`` uses an Optuna study as a shared
work queue (one enqueued trial per cell) on any RDB storage (SQLite file,
PostgreSQL, MySQL) or journal file: every worker started with the same
``--storage`` and ``--study-name`` pulls cells until every cell is done. The trial's value is the number of tidy rows the cell wrote; the
results themselves go to the results directory (give every worker the same
shared directory, or merge the per-worker tables afterwards).
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Sequence
from concurrent.futures import as_completed
from dataclasses import dataclass
from pathlib import Path

from genil.configuration.config import ExperimentConfig
from genil.core.data import DemoSet
from genil.core.tasks import get_task
from genil.demos.training import make_demo_sets
from genil.infra.devices import selected_device
from genil.infra.errors import GenilError, check_unique
from genil.infra.progress import Log, make_log
from genil.infra.store import check_writable
from genil.infra.workers import WorkerPool, in_worker, stoppable
from genil.methods.registry import get_method
from genil.runs.run_spec import RunContext, RunSpec
from genil.runs.runner import RunResult, check_stage, execute, preflight
from genil.runs.variants import RUN_SECTIONS, changes_label

MAX_SEED = 2**63 - 1  # seeds are stored in int64 table columns


@dataclass(frozen=True)
class GridOptions:
    stage: str
    results_dir: Path
    cache_dir: Path
    torch_threads: int = 1
    command: str = ""
    quiet: bool = False
    skip_recorded: bool = False  # leave out cells whose rows are in the results tables (genil.runs.recorded)
    policy_on_cpu: bool = False  # run a policy stage that needs a GPU (see needs_gpu) on the CPU anyway

    def __post_init__(self) -> None:
        check_stage(self.stage)  # fail before the grid starts, not at its first cell

    def stage_of(self, spec: RunSpec, device: str) -> str:
        """The stage ``spec``'s cell runs on ``device``: ``all`` is the extrapolation stage alone where the policy
        stage needs a GPU that ``device`` is not (unless ``policy_on_cpu``)."""
        cpu_only = needs_gpu(spec) and device == "cpu" and not self.policy_on_cpu
        return "extrapolation" if cpu_only and self.stage == "all" else self.stage


def needs_gpu(spec: RunSpec) -> bool:
    """Whether ``spec``'s policy stage needs a GPU (:meth:`genil.core.tasks.Task.policy_needs_gpu`)."""
    return get_task(spec.task).policy_needs_gpu(spec.preset)


def gpu_notice(specs: Sequence[RunSpec], options: GridOptions, device: str) -> str | None:
    """The one line a grid prints when some cells' policy stage needs a GPU and ``device`` is the CPU; an
    explicit ``--stage policy`` there is an error that says how to run it anyway."""
    tasks = sorted({s.task for s in specs if needs_gpu(s)})
    if not tasks or device != "cpu" or options.policy_on_cpu or options.stage == "extrapolation":
        return None
    presets = ", ".join(sorted({s.preset for s in specs if needs_gpu(s)}))
    if options.stage == "policy":
        raise GenilError(f"the Atari policy stage ({', '.join(tasks)}) needs a GPU at preset {presets} and none is "
                         "here; run it where torch sees one, or pass --policy-on-cpu to run it on the CPU anyway")
    return (f"{', '.join(tasks)}: the Atari policy stage needs a GPU at preset {presets} and none is here, so these "
            "cells run the extrapolation stage only (--policy-on-cpu runs the policy stage on the CPU anyway)")


def expand(tasks: Sequence[str], methods: Sequence[str], seeds: Sequence[int], preset: str,
           overrides: Sequence[str] = (), variant: str | None = None,
           demo_seeds: Sequence[int] | None = None, demos: str | None = None) -> list[RunSpec]:
    """Every (task, method, demonstrator, seed) cell, validated before anything runs.

    ``variant``: the rows' label; None labels each method's cells by the changes it reads
    (:func:`genil.runs.variants.changes_label`). A method's cells keep only the overrides of the
    sections it reads, so its parameters rows never list a field its run ignored.
    Without ``demo_seeds`` seed ``s`` learns from demonstrator ``s mod
    demos.n_demonstrators``; with them, every demonstrator is crossed with
    every seed. ``demos`` names an imported demo set, which is demonstrator 0.
    """
    for task in tasks:
        get_task(task)
    for method in methods:
        get_method(method)
    if demos is not None and demo_seeds is not None:
        raise GenilError(f"--demos {demos} is one imported demo set; it has no demonstrator seeds to choose (drop --demo-seeds)")
    for flag, values in (("--tasks", tasks), ("--methods", methods), ("--seeds", seeds), ("--demo-seeds", demo_seeds or ())):
        check_unique(flag, values)
    for seed in [*seeds, *(demo_seeds or ())]:
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
            raise GenilError(f"seed {seed} is out of range; a seed must be an integer in 0..{MAX_SEED} (2^63 - 1)")
    if not (tasks and methods and seeds) or (demo_seeds is not None and not demo_seeds):
        raise GenilError("the grid has no runs: give at least one task, one method and one seed")
    specs = []
    for task in tasks:  # presets and overrides are checked here, not hours into the grid
        config = RunSpec(task, methods[0], seeds[0], preset, tuple(overrides)).config()
        units = ([(d, s) for d in demo_seeds for s in seeds] if demo_seeds is not None
                 else [(0 if demos else s % config.demos.n_demonstrators, s) for s in seeds])
        reads = {m: (*get_method(m).sections, *RUN_SECTIONS) for m in methods}
        labels = {m: variant or changes_label(config, reads[m], demos) for m in methods}
        own = {m: tuple(o for o in overrides if o.split("=", 1)[0].strip().split(".", 1)[0] in reads[m]) for m in methods}
        specs += [RunSpec(task, m, s, preset, own[m], labels[m], d, demos)
                  for m, (d, s) in itertools.product(methods, units)]
    return specs


def _execute(run: RunContext, options: GridOptions) -> RunResult:
    return execute(run, options.stage_of(run.spec, selected_device()), results_dir=options.results_dir,
                   cache_dir=options.cache_dir, command=options.command, quiet=options.quiet)


def prepare_demos(runs: Sequence[RunContext], options: GridOptions, jobs: int = 1) -> list[DemoSet | None]:
    """Train every demonstrator the grid's cells (resolved: :func:`preflight`) need, each once; per cell its
    demo set (None for a cell on an imported set, loaded when the run was resolved)."""
    requests: dict[tuple, tuple[ExperimentConfig, int]] = {}
    cells: list[tuple | None] = []
    for run in runs:
        if run.spec.demos is not None:  # nothing to train: the imported set was loaded when the run was resolved
            cells.append(None)
            continue
        config, demonstrator = run.config, run.spec.demonstrator
        cells.append((run.spec.task, repr(config.demos), demonstrator))
        requests.setdefault(cells[-1], (config, demonstrator))
    made = dict(zip(requests, make_demo_sets(list(requests.values()), options.cache_dir, jobs=jobs,
                                             torch_threads=options.torch_threads, quiet=options.quiet), strict=True))
    return [None if cell is None else made[cell] for cell in cells]


def unrecorded(runs: list[RunContext], options: GridOptions, jobs: int) -> list[RunContext]:
    """The cells whose rows are not yet in the results tables, after checking that every cell's demo set is
    the one the results directory recorded (see :mod:`genil.runs.recorded`)."""
    from genil.runs.recorded import check_demo_sets_match, recorded_runs

    demo_sets = prepare_demos(runs, options, jobs)
    trained = [(run, demo_set) for run, demo_set in zip(runs, demo_sets, strict=True) if demo_set is not None]
    check_demo_sets_match([r for r, _ in trained], [d for _, d in trained], options.results_dir)
    # A cell whose policy stage needs a GPU this machine lacks is recorded by its extrapolation rows.
    done = recorded_runs(runs, [options.stage_of(run.spec, selected_device()) for run in runs], options.results_dir)
    make_log(quiet=options.quiet)(f"--skip-recorded: {sum(done)} of {len(runs)} cells are in {options.results_dir}; "
                                  f"running the other {len(runs) - sum(done)}")
    return [run for run, recorded in zip(runs, done, strict=True) if not recorded]


def run_grid(specs: Sequence[RunSpec], options: GridOptions, jobs: int = 1) -> list[RunResult]:
    """Run every cell; raise one GenilError listing the failed cells, after the rest finished."""
    check_writable(options.results_dir, "results directory")
    check_writable(options.cache_dir, "cache directory")
    # Each cell resolved once, here: one clear error before any cell runs, not one per cell after hours.
    runs = [preflight(spec, options.results_dir, options.cache_dir) for spec in specs]
    if options.skip_recorded:
        runs = unrecorded(runs, options, jobs)
        specs = [run.spec for run in runs]
    elif jobs > 1:
        prepare_demos(runs, options, jobs)
    if not runs:
        return []
    if len(runs) == 1:  # a single run raises its own error, not a one-line failure list
        return [_execute(runs[0], options)]
    results: list[RunResult] = []
    failures: list[str] = []
    if jobs <= 1:
        for spec, run in zip(specs, runs, strict=True):
            try:
                results.append(_execute(run, options))
            except GenilError as error:
                failures.append(f"{spec.label()}: {error}")
    else:
        with WorkerPool(jobs, options.torch_threads) as pool, stoppable(pool):
            futures = {pool.submit(in_worker, _execute, run, options): spec for spec, run in zip(specs, runs, strict=True)}
            for future in as_completed(futures):
                try:
                    results.append(future.result())
                except GenilError as error:
                    failures.append(f"{futures[future].label()}: {error}")
    if failures:
        raise GenilError(f"{len(failures)} of {len(specs)} runs failed:\n  " + "\n  ".join(failures))
    return results


GRID_ATTR = "genil_grid"


def _cell_trials(study) -> dict[str, list]:
    """The study's trials per cell label (trials that lost a claim race carry no cell)."""
    cells: dict[str, list] = {}
    for trial in study.get_trials(deepcopy=False):
        if "cell" in trial.user_attrs:
            cells.setdefault(trial.user_attrs["cell"], []).append(trial)
    return cells


def _cell_status(trials: Sequence) -> str:
    """``complete``, ``live`` (waiting or running), ``error: <message>`` (its last trial failed on bad input), or ``open``."""
    from optuna.trial import TrialState

    states = {t.state for t in trials}
    if TrialState.COMPLETE in states:
        return "complete"
    if states & {TrialState.WAITING, TrialState.RUNNING}:
        return "live"
    last = max(trials, key=lambda t: t.number)
    return f"error: {last.user_attrs['error']}" if "error" in last.user_attrs else "open"


def _superseded(trials: Sequence, number: int) -> bool:
    """Whether claimed trial ``number`` must not run: its cell is done, or a lower-numbered trial holds it.

    Every worker applies this rule alike to the trials of one cell, so of two
    trials of a cell enqueued twice (two workers re-enqueueing it at once)
    exactly one runs.
    """
    from optuna.trial import TrialState

    return any(t.state == TrialState.COMPLETE or (t.number < number and t.state in (TrialState.WAITING, TrialState.RUNNING))
               for t in trials if t.number != number)


def _open_grid_study(storage: str, study_name: str, identity: dict):
    from genil.infra.studies import open_study

    study = open_study(storage, study_name, direction="maximize")
    stored = study.user_attrs.get(GRID_ATTR)
    if stored is None:
        study.set_user_attr(GRID_ATTR, identity)
    elif stored != identity:
        extra, missing = sorted(set(stored["cells"]) - set(identity["cells"])), sorted(set(identity["cells"]) - set(stored["cells"]))
        raise GenilError(
            f"study {study_name!r} holds another grid (stage {stored['stage']!r}, {len(stored['cells'])} cells; "
            f"only in the study: {extra[:3]}, only in this command: {missing[:3]}, stage here {identity['stage']!r}); "
            "repeat the study's --tasks/--methods/--seeds/--preset/--set/--stage or pass another --study-name"
        )
    return study


def _run_claimed_cell(study, cells: dict[str, RunContext], options: GridOptions, heartbeat: float, log: Log,
                      study_name: str) -> int:
    """Claim the next waiting cell of ``study`` and run it; returns 1 when it ran here (0: none to claim, or superseded).

    A cell that fails with a user error is marked failed with its message; any other exception is raised."""
    import optuna
    from optuna.trial import TrialState

    from genil.infra.studies import Heartbeat

    trial = study.ask()
    label = trial.user_attrs.get("cell")
    if label is None:  # another worker claimed the last waiting cell first; this is a fresh, empty trial
        trial.set_user_attr("surplus", True)
        study.tell(trial, state=TrialState.FAIL)
        return 0
    if _superseded(_cell_trials(study).get(label, []), trial.number):
        study.tell(trial, state=TrialState.PRUNED)
        return 0
    trial.suggest_categorical("cell", sorted(cells))
    try:
        with Heartbeat(trial, heartbeat, log):
            result = _execute(cells[label], options)
    except GenilError as error:
        trial.set_user_attr("error", str(error)[:2000])
        study.tell(trial, state=TrialState.FAIL, skip_if_finished=True)
        return 0
    except BaseException as error:
        trial.set_user_attr("fail_reason", f"{type(error).__name__}: {error}"[:500])
        study.tell(trial, state=TrialState.FAIL, skip_if_finished=True)
        raise
    try:
        study.tell(trial, float(len(result.rows)))
    except optuna.exceptions.UpdateFinishedTrialError:
        log(f"grid {study_name}: {label} was marked FAIL by another worker (its heartbeat looked stale) and "
            "is run again there; its rows are upserted, never doubled. Raise --heartbeat if this machine is overloaded")
    return 1


def run_grid_distributed(specs: Sequence[RunSpec], options: GridOptions, storage: str, study_name: str,
                         heartbeat: float = 30.0, poll: float | None = None) -> int:
    """Pull cells of the grid from a shared Optuna study until every cell is done; returns cells run here.

    Each cell is an enqueued (WAITING) trial with user attribute ``cell``; a
    worker claims one by moving it to RUNNING, which every storage does
    atomically (a row lock on an RDB), so no cell runs twice. A running cell
    beats (:class:`genil.infra.studies.Heartbeat`); a cell whose worker died is
    failed after :data:`genil.infra.studies.STALE_AFTER_BEATS` missed beats and
    enqueued again. A cell that fails with a user error is not retried:
    the failures are raised together once no cell is left.
    """
    from optuna.trial import TrialState

    from genil.infra.studies import STALE_AFTER_BEATS, StaleWatch, check_heartbeat, storage_connection

    check_heartbeat(heartbeat)
    check_writable(options.results_dir, "results directory")
    cells = {spec.label(): preflight(spec, options.results_dir, options.cache_dir) for spec in specs}
    log = make_log(quiet=options.quiet)
    poll = min(heartbeat, 2.0) if poll is None else poll
    done = 0
    with storage_connection(storage):
        study = _open_grid_study(storage, study_name, {"cells": sorted(cells), "stage": options.stage})
        watch = StaleWatch(STALE_AFTER_BEATS * heartbeat, log, f"grid {study_name}")
        prepared, first = False, True
        while True:
            watch.check(study)
            status = {label: _cell_status(trials) for label, trials in _cell_trials(study).items()}
            errors = {label: s.removeprefix("error: ") for label, s in status.items() if label in cells and s.startswith("error: ")}
            if first:  # a worker (re)started by hand retries the cells that failed: their input may be fixed now
                errors, first = {}, False
            open_cells = [label for label in sorted(cells) if status.get(label) != "complete" and label not in errors]
            if not open_cells:
                break
            for label in open_cells:
                if status.get(label) != "live":
                    study.enqueue_trial({"cell": label}, user_attrs={"cell": label})
            if not study.get_trials(deepcopy=False, states=(TrialState.WAITING,)):
                time.sleep(poll)  # the last cells run in other workers; wait in case one of them dies
                continue
            if not prepared:
                prepare_demos(list(cells.values()), options)
                prepared = True
            done += _run_claimed_cell(study, cells, options, heartbeat, log, study_name)
    if errors:
        raise GenilError(f"{len(errors)} of {len(cells)} cells failed:\n  "
                         + "\n  ".join(f"{label}: {message}" for label, message in sorted(errors.items())))
    return done


def grid_worker(specs: Sequence[RunSpec], options: GridOptions, storage: str, study_name: str,
                heartbeat: float) -> int:
    """One worker of a launched grid (:mod:`genil.runs.launcher`): ``options.torch_threads`` torch threads,
    then :func:`run_grid_distributed`; returns the cells it ran."""
    import torch

    torch.set_num_threads(options.torch_threads)
    return run_grid_distributed(specs, options, storage, study_name, heartbeat=heartbeat)
