"""One run = (task, method, demonstrator, seed, preset[, overrides]) through its stages, rows into the tidy tables.

The run is resolved once (:func:`genil.runs.run_spec.resolve_run`: spec, config, task, method, key,
directory) and that :class:`~genil.runs.run_spec.RunContext` is handed to each stage in turn:
:mod:`~genil.runs.fit_stage`, :mod:`~genil.runs.extrapolation_stage`,
:mod:`~genil.runs.policy_stage`; :mod:`~genil.runs.rows` turns their results into tidy rows.
Every file is written atomically and each stage's file is written last, so a killed run resumes at the
first missing piece and a finished one is skipped.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from genil.configuration.config import to_dict
from genil.core.data import DemoSet
from genil.demos.training import load_or_create_demos
from genil.infra.devices import selected_device
from genil.infra.errors import GenilError, unknown_name
from genil.infra.progress import make_log
from genil.infra.provenance import code_version, record_run
from genil.infra.results import (
    PARAMETERS_FILE,
    POINT_COLUMNS,
    POINT_KEY,
    POINTS_FILE,
    RUN_COLUMNS,
    RUN_IDENTITY,
    RUN_KEY,
    check_results,
    table_path,
    upsert,
    upsert_parameters,
)
from genil.rl.curves import CURVE_MAP_FILE, CURVES_FILE, curve_rows, record_curves
from genil.runs import STAGES
from genil.runs.extrapolation_stage import extrapolation_stage
from genil.runs.fit_stage import fit_or_load
from genil.runs.policy_stage import policy_stage
from genil.runs.rows import demo_returns, parameter_rows, point_rows, run_identity, tidy_rows
from genil.runs.run_spec import RunContext, RunSpec, resolve_run
from genil.runs.stages import CorruptStage, read_extrapolation
from genil.runs.variants import RUN_SECTIONS, check_variant, register_variant


def check_stage(stage: str) -> None:
    if stage not in STAGES:
        raise GenilError(unknown_name("stage", stage, STAGES))


@dataclass
class RunResult:
    spec: RunSpec
    directory: Path
    rows: pd.DataFrame
    points: pd.DataFrame
    cached_stages: list[str] = field(default_factory=list)


def preflight(spec: RunSpec, results_dir: Path, cache_dir: Path) -> RunContext:
    """The run resolved, after refusing, before any compute, one whose rows could not be stored
    (see :func:`check_storable`); hand it to :func:`execute` so that it is resolved once."""
    run = resolve_run(spec, cache_dir)
    check_storable(run, results_dir)
    return run


def check_storable(run: RunContext, results_dir: Path) -> None:
    """Refuse a run whose variant label names another configuration, or whose tables are unreadable
    or hold this run under another config hash."""
    spec = run.spec
    check_variant(results_dir, spec.variant, run.config, (*run.method.sections, *RUN_SECTIONS))
    check_results(results_dir, spec.preset, run_identity(spec, run.key), others=(CURVES_FILE, CURVE_MAP_FILE))


def check_horizon(demo_set: DemoSet, horizon: int | None) -> None:
    """Refuse an evaluation horizon over which the good demo does not beat the bad one: it would invert the score."""
    full_bad, full_good = demo_returns(demo_set, None)
    bad, good = demo_returns(demo_set, horizon)
    if full_good > full_bad and good <= bad:
        raise GenilError(
            f"over policy.max_episode_steps={horizon} steps the good demo's return ({good:.1f}) is not above the bad "
            f"demo's ({bad:.1f}), so the normalised score would rank policies backwards; raise policy.max_episode_steps "
            f"(the demos last {len(demo_set.trajectories[demo_set.bad])} and {len(demo_set.trajectories[demo_set.good])} steps) or leave it unset"
        )


def execute(
    spec: RunSpec | RunContext,
    stage: str,
    *,
    results_dir: Path,
    cache_dir: Path,
    command: str = "",
    quiet: bool = False,
) -> RunResult:
    """Run (or resume, or skip) one run's stages and upsert its rows into the tidy tables.

    ``spec``: a :class:`RunSpec`, resolved here, or a :class:`RunContext` already resolved (:func:`preflight`),
    handed to every stage as it is."""
    check_stage(stage)
    run = spec if isinstance(spec, RunContext) else resolve_run(spec, cache_dir)
    spec, config, imported, key, directory = run.spec, run.config, run.imported, run.key, run.directory
    check_storable(run, results_dir)
    directory.mkdir(parents=True, exist_ok=True)
    log = make_log(directory / "log.txt", quiet=quiet)
    imported_demos = None if imported is None else {"name": spec.demos, "sha256": imported.metadata["sha256"]}
    record_run(directory, {"spec": to_dict(spec), "config": config.to_dict(), "key": key, "imported_demos": imported_demos},
               selected_device(), command)
    log(f"{spec.label()}: stage {stage}, run directory {directory}")

    demo_set = imported if imported is not None else load_or_create_demos(config, cache_dir, log, spec.demonstrator)[0]
    if stage in ("policy", "all"):
        check_horizon(demo_set, config.policy.max_episode_steps)
    learned, fit_cached = fit_or_load(run, demo_set, log)
    cached = ["fit"] if fit_cached else []
    extrapolation = None
    if stage in ("extrapolation", "all"):
        stored = read_extrapolation(directory / "extrapolation.json")
        cached += ["extrapolation"] if stored is not None and not isinstance(stored, CorruptStage) else []
        extrapolation = extrapolation_stage(run, learned, demo_set, log)
        if extrapolation is not None:
            m = extrapolation["metrics"]
            log(f"{spec.label()}: unseen spearman {m['spearman']:.3f}, kendall {m['kendall']:.3f}, "
                f"length-controlled {m['partial_spearman_length']:.3f}")
    policies: list[dict] = []
    if stage in ("policy", "all"):
        policies = policy_stage(run, learned, log)

    rows = tidy_rows(spec, key, code_version(), demo_set, extrapolation, policies, config.policy.max_episode_steps)
    points = point_rows(spec, key, extrapolation)
    register_variant(results_dir, spec.variant, config, (*run.method.sections, *RUN_SECTIONS))
    if not rows.empty:
        upsert(table_path(results_dir, spec.preset), rows, RUN_KEY, RUN_COLUMNS)
    if not points.empty:
        upsert(table_path(results_dir, spec.preset, POINTS_FILE), points, POINT_KEY, POINT_COLUMNS)
    if spec.overrides and not rows.empty:
        upsert_parameters(table_path(results_dir, spec.preset, PARAMETERS_FILE), parameter_rows(spec, key, config))
    curves = curve_rows({c: rows[c].iloc[0] for c in RUN_IDENTITY}, directory, [p["trial"] for p in policies]) if policies else None
    if curves is not None and not curves.empty:
        record_curves(results_dir, spec.preset, curves)
    return RunResult(spec, directory, rows, points, cached)
