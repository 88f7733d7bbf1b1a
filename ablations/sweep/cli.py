"""``python -m ablations.sweep``: the command line (``run`` and ``summary``) over one study per task."""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from collections.abc import Sequence
from datetime import timedelta
from pathlib import Path

import optuna

from ablations.sweep.heldout import DEFAULT_HELDOUT_SEEDS, HELDOUT_SEED_BASE, heldout_check, heldout_seeds
from ablations.sweep.objective import METHOD, OBJECTIVES, SweepContext, make_evaluator
from ablations.sweep.report import summarise_study, trial_rows, write_summary, write_trial_table
from ablations.sweep.space import DEFAULT_PARAMS, Param, known_params, parse_space, searched_fields
from ablations.sweep.study import context_from_study, open_sweep_study
from ablations.sweep.workers import run_worker, stale_retry
from genil.cli import guarded
from genil.cli.arguments import (
    Parser,
    add_launcher,
    add_overrides,
    add_run_options,
    add_tasks,
    default_cache,
)
from genil.core.tasks import PAPER_TASKS
from genil.infra.errors import ConfigError, GenilError
from genil.infra.progress import Log, make_log
from genil.infra.studies import (
    STALE_AFTER_BEATS,
    check_heartbeat,
    optuna_beats,
    rdb_heartbeat,
    redact,
    resolve_storage,
    storage_connection,
    storage_file,
)
from genil.runs.run_spec import RunSpec

DEFAULT_STUDY_NAME = "genil-sweep-{task}-{objective}-{preset}"


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="python -m ablations.sweep",
        description="Optuna studies over GenIL's genetic hyper-parameters. First argument: run (default) or summary.",
        epilog=f"Parameters: {known_params()}",
    )
    add_tasks(parser, "--task", nargs="+", default=list(PAPER_TASKS),
              help="tasks, one study each (default: the paper's five)")
    parser.add_argument("--objective", choices=OBJECTIVES, default="extrapolation")
    parser.add_argument("--trials", type=int, default=20, help="finished (complete + pruned) trials per study, across all workers")
    parser.add_argument("--seeds", type=int, default=3, help="seeds per trial: 0..S-1 (default: 3)")
    parser.add_argument("--heldout-seeds", type=int, default=None,
                        help=f"fresh seeds {HELDOUT_SEED_BASE}.. for the best configuration's held-out check "
                             f"(default: {DEFAULT_HELDOUT_SEEDS}, or the study's stored check in `summary`; 0: skip)")
    parser.add_argument("--demonstrators", type=int, nargs="+", default=None, metavar="SEED",
                        help="demonstrator seeds the trials learn from: seed s uses the (s mod N)-th listed "
                             "(default: demonstrator s mod the preset's n_demonstrators)")
    parser.add_argument("--params", nargs="+", default=None, metavar="NAME",
                        help=f"parameters to search (default: {' '.join(DEFAULT_PARAMS)})")
    parser.add_argument("--space", action="extend", nargs="+", default=[], metavar="NAME=LOW:HIGH",
                        help="change a parameter's range, e.g. n_offspring=4:24 (also adds it to the search)")
    add_overrides(parser, "config override applied to every trial, e.g. --set snippets.n_pairs=1000 (repeatable)")
    parser.add_argument("--storage", default=None,
                        help="sqlite:///path.db, postgresql://user:pass@host/db, mysql://..., or journal:path "
                             "(default: sqlite:///<results-dir>/<preset>/sweeps.db)")
    parser.add_argument("--study-name", default=DEFAULT_STUDY_NAME,
                        help="study name; {task}, {objective}, {preset} are filled in, and -{task} is appended when "
                             f"the name lacks {{task}} (default: {DEFAULT_STUDY_NAME})")
    parser.add_argument("--sampler-seed", type=int, default=0)
    parser.add_argument("--startup-trials", type=int, default=10, help="random trials before TPE models the space")
    parser.add_argument("--pruner", choices=("median", "none"), default="median")
    parser.add_argument("--heartbeat", type=float, default=30.0,
                        help=f"seconds between a running trial's heartbeats (whole seconds on an RDB storage, where "
                             f"Optuna records them); after {STALE_AFTER_BEATS} missed beats the trial is marked failed "
                             "and its parameters are run again (default: 30)")
    add_run_options(parser)
    add_launcher(parser)
    parser.add_argument("--verbose", action="store_true", help="also show every run's own progress lines")
    return parser


LAUNCH_FLAGS = ("--launcher", "--workers", "--slurm-partition", "--slurm-time", "--launch-dir")


def worker_argv(argv: Sequence[str]) -> list[str]:
    """``argv`` less the launch flags (each takes one value): what each launched worker runs."""
    kept, skip = [], False
    for item in argv:
        if skip:
            skip = False
        elif item in LAUNCH_FLAGS:
            skip = True
        elif not item.startswith(tuple(f"{flag}=" for flag in LAUNCH_FLAGS)):
            kept.append(item)
    return kept


def sweep_worker(argv: Sequence[str]) -> int:
    """One launched sweep worker: ``python -m ablations.sweep run`` with ``argv``; its exit status."""
    return main(["run", *argv])


def launch(args: argparse.Namespace, argv: Sequence[str]) -> int:
    """``run --launcher``: the same sweep in ``args.workers`` workers on one shared --storage (see
    :mod:`genil.runs.launcher`)."""
    from genil.runs.launcher import Launch, launch_workers

    if args.storage is None and args.launcher == "slurm":
        raise GenilError("--launcher slurm: workers on other machines need a shared --storage (postgresql://...)")
    storage = args.storage or default_storage(args.results_dir, args.preset)
    worker = [*worker_argv(argv), "--storage", storage] if args.storage is None else worker_argv(argv)
    launch = Launch.from_args(args)
    codes = launch_workers(sweep_worker, (worker,), launch, make_log(quiet=False))
    if codes is not None and any(codes):
        raise GenilError(f"{sum(1 for c in codes if c)} of {len(codes)} sweep workers failed; their logs are in "
                         f"{launch.folder}")
    return 0


def study_name_for(template: str, task: str, objective: str, preset: str, n_tasks: int) -> str:
    if "{task}" not in template and n_tasks > 1:
        template += "-{task}"
    try:
        return template.format(task=task, objective=objective, preset=preset)
    except (KeyError, IndexError, ValueError) as error:
        raise GenilError(f"--study-name {template!r}: only {{task}}, {{objective}}, {{preset}} may be filled in ({error})") from None


def default_storage(results_dir: Path, preset: str) -> str:
    return "sqlite:///" + str((Path(results_dir) / preset / "sweeps.db").resolve())


def _validate(args: argparse.Namespace) -> None:
    if args.trials < 1:
        raise ConfigError(f"--trials must be >= 1, got {args.trials}")
    if not 1 <= args.seeds <= HELDOUT_SEED_BASE:
        raise ConfigError(f"--seeds must be in 1..{HELDOUT_SEED_BASE} (held-out seeds start at {HELDOUT_SEED_BASE}), got {args.seeds}")
    if args.heldout_seeds is not None and args.heldout_seeds < 0:
        raise ConfigError(f"--heldout-seeds must be >= 0, got {args.heldout_seeds}")
    if args.startup_trials < 0:
        raise ConfigError(f"--startup-trials must be >= 0, got {args.startup_trials}")
    check_heartbeat(args.heartbeat)
    if args.demonstrators is not None and (min(args.demonstrators) < 0 or len(set(args.demonstrators)) != len(args.demonstrators)):
        raise ConfigError(f"--demonstrators must be distinct seeds >= 0, got {args.demonstrators}")
    if len(set(args.task)) != len(args.task):
        raise ConfigError(f"--task lists a task twice: {args.task}")


def _prepare_demos(ctx: SweepContext, cache_dir: Path, log: Log, heldout: int) -> None:
    """Train / record the demos of every demonstrator the trial and held-out seeds learn from, before any trial."""
    from genil.demos.training import load_or_create_demos

    config = RunSpec(ctx.task, METHOD, 0, ctx.preset, ctx.base_overrides).config()
    seeds = [*ctx.seeds, *heldout_seeds(heldout)]
    for demonstrator in sorted({ctx.spec(s, ctx.base_overrides, "default").resolved(config).demonstrator for s in seeds}):
        load_or_create_demos(config, cache_dir, log, demonstrator)


def _has_optuna_tables(url: str) -> bool:
    """Whether the database server at ``url`` already has Optuna's tables; looked up without creating them (opening
    an Optuna RDB storage would). Unreachable: an error naming the URL."""
    import sqlalchemy

    engine = sqlalchemy.create_engine(url)
    try:
        with engine.connect() as connection:
            return sqlalchemy.inspect(connection).has_table("studies")
    except sqlalchemy.exc.SQLAlchemyError as error:
        raise GenilError(f"cannot reach the sweep storage {redact(url)} ({type(error).__name__}); check the URL "
                         "and that the database is running") from None
    finally:
        engine.dispose()


def sweep(args: argparse.Namespace, mode: str) -> int:
    # Study.optimize logs every failed trial with its traceback; this worker logs each trial itself,
    # and an error that stops it reaches the user as one `error:` line.
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    _validate(args)
    space = parse_space(args.space, args.params)
    searched = searched_fields(space)
    for item in args.overrides:
        if item.partition("=")[0].strip() in searched:
            raise ConfigError(f"--set {item}: the sweep searches {item.partition('=')[0].strip()}; drop the --set, "
                              "or leave that parameter out of --params / --space")
    log = make_log(Path(args.results_dir) / "sweeps" / args.preset / "sweep.log", quiet=args.quiet)
    storage_url = args.storage or default_storage(args.results_dir, args.preset)
    stored = storage_file(storage_url)
    if mode == "summary" and stored is not None and not stored.is_file():  # a view reads; it creates no storage
        raise GenilError(f"no sweep storage at {stored}; run `python -m ablations.sweep run ...` first, or pass "
                         "the --storage (and --results-dir) that sweep used")
    if mode == "summary" and stored is None and not _has_optuna_tables(storage_url):
        raise GenilError(f"{redact(storage_url)} holds no Optuna study tables, so no sweep ran there; run "
                         "`python -m ablations.sweep run ...` on it first, or pass the --storage that sweep used")
    with storage_connection(storage_url):
        return _sweep(args, mode, space, log, storage_url)


def _sweep(args: argparse.Namespace, mode: str, space: dict[str, Param], log: Log, storage_url: str) -> int:
    grace = STALE_AFTER_BEATS * rdb_heartbeat(args.heartbeat)
    storage = resolve_storage(storage_url, heartbeat=args.heartbeat, on_stale=stale_retry(log, grace))
    evaluate = make_evaluator(args.objective, args.results_dir, args.cache_dir, shlex.join(sys.argv),
                              quiet=args.quiet or not args.verbose)
    seeds = tuple(range(args.seeds))
    summaries, frames = [], []
    for task in args.task:
        ctx = SweepContext(task, args.objective, args.preset, seeds, space, evaluate, tuple(args.overrides),
                           args.sampler_seed, args.startup_trials, tuple(args.demonstrators or ()))
        RunSpec(task, METHOD, 0, args.preset, ctx.base_overrides).config()  # bad --set fails before any work
        name = study_name_for(args.study_name, task, args.objective, args.preset, len(args.task))
        study = open_sweep_study(storage, name, ctx, args.pruner, create=(mode == "run"))
        n_heldout = args.heldout_seeds
        if mode == "summary":
            ctx = context_from_study(study, ctx)
        else:
            n_heldout = DEFAULT_HELDOUT_SEEDS if n_heldout is None else n_heldout
            _prepare_demos(ctx, args.cache_dir, log, n_heldout)
            log(f"sweep {task}: study {name!r} on {redact(storage_url)}; {args.trials} trials x {len(seeds)} seeds; "
                f"space {', '.join(p.describe() for p in space.values())}")
            started = time.perf_counter()
            report = run_worker(study, ctx, args.trials, log, heartbeat=args.heartbeat,
                                storage_beats=optuna_beats(storage_url))
            log(f"sweep {task}: study complete; this worker ran {report.ran} trial(s) in "
                f"{timedelta(seconds=round(time.perf_counter() - started))}")
        # Every worker ends here once the study is complete; on one host the first does the check, the rest reuse it.
        from genil.infra.store import locked

        with locked(Path(args.results_dir) / "sweeps" / args.preset / f"heldout-{name}"):
            heldout_check(study, ctx, n_heldout, log)
        frames.append(trial_rows(study, ctx))
        summaries.append(summarise_study(study, ctx))
    table = write_trial_table(args.results_dir, args.preset, frames)
    text, path, figure = write_summary(args.results_dir, args.preset, args.objective, summaries)
    print(text)
    log(f"trial table {table}; summary {path}" + (f"; figure {figure}" if figure else ""))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    mode = "run"
    if argv and argv[0] in ("run", "summary"):
        mode = argv.pop(0)
    def run() -> int:
        import torch

        args = build_parser().parse_args(argv)
        if args.cache_dir is None:
            args.cache_dir = default_cache()
        torch.set_num_threads(max(1, args.torch_threads))
        if args.launcher:
            if mode != "run":
                raise GenilError("--launcher starts workers of `run`; a summary is read by one process")
            return launch(args, argv)
        return sweep(args, mode)

    return guarded(run)

