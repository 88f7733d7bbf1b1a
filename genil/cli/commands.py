"""``python -m genil``: demos (and demos import, export, archive, restore), run, grid, leaderboard, compare, plan,
config, verdicts, db.

Bad input ends with one ``error:`` line naming the input and the fix, and
exit status 2; nothing already stored is overwritten.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from genil.cli.arguments import (
    DEMONSTRATOR_SEED,
    RUN_SEED,
    Parser,
    add_device,
    add_launcher,
    add_methods,
    add_overrides,
    add_preset,
    add_quiet,
    add_results_dir,
    add_run_options,
    add_stage,
    add_tasks,
    default_cache,
    whole_number,
)
from genil.cli.demos import add_demos
from genil.infra.errors import GenilError
from genil.methods.registry import method_names

__all__ = ["build_parser", "guarded", "main"]


def _common(parser: argparse.ArgumentParser) -> None:
    add_run_options(parser)
    add_device(parser)
    add_overrides(parser, help=OVERRIDE_HELP)


OVERRIDE_HELP = ("override one config field, e.g. --set genetic.crossover_step=5 (repeatable); "
                 "`python -m genil config --preset P --task T` lists every field")


def _view(parser: argparse.ArgumentParser) -> None:
    """A view of the tidy tables: which preset, where the tables are; nothing runs, so no cache or torch."""
    add_preset(parser)
    add_results_dir(parser)
    add_quiet(parser)


def _unit(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--unit", choices=("demonstrator", "run"), default=None,
                        help="statistical unit: one demonstrator (its seeds averaged first; the default), or one "
                             "(demonstrator, seed) run, treating seeds as independent (the old seed-level analysis)")


def _policy_on_cpu(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--policy-on-cpu", action="store_true",
                        help="on the CPU, `--stage all` runs Atari's extrapolation stage only above the smoke preset "
                             "(its CNN PPO is hours per policy there); this runs its policy stage on the CPU anyway")


def _grid_options(args: argparse.Namespace):
    from genil.runs.grid import GridOptions

    return GridOptions(stage=args.stage, results_dir=args.results_dir, cache_dir=args.cache_dir,
                       torch_threads=args.torch_threads, command=shlex.join(sys.argv), quiet=args.quiet,
                       skip_recorded=getattr(args, "skip_recorded", False), policy_on_cpu=args.policy_on_cpu)


def _checked_options(args: argparse.Namespace, specs):
    """The grid's options; the one line on cells whose policy stage needs a GPU this machine lacks."""
    from genil.infra.devices import selected_device
    from genil.runs.grid import gpu_notice

    options = _grid_options(args)
    notice = gpu_notice(specs, options, selected_device())
    if notice:
        print(notice, file=sys.stderr)
    return options


def _summarise_results(results) -> None:
    for result in results:
        cached = f" (cached: {', '.join(result.cached_stages)})" if result.cached_stages else ""
        headline = result.rows[result.rows["metric"].isin(["spearman", "return_mean"])]
        values = ", ".join(f"{r.metric}[{r.trial}]={r.value:.3f}" for r in headline.itertuples())
        print(f"{result.spec.label()}: {values or 'no rows'}{cached}")


def cmd_run(args: argparse.Namespace) -> int:
    from genil.runs.grid import expand, run_grid

    demo_seeds = None if args.demo_seed is None else [args.demo_seed]
    specs = expand([args.task], [args.method], [args.seed], args.preset, args.overrides,
                   args.variant, demo_seeds, args.demos)
    _summarise_results(run_grid(specs, _checked_options(args, specs)))
    return 0


def cmd_grid(args: argparse.Namespace) -> int:
    from genil.runs.grid import expand, run_grid, run_grid_distributed

    specs = expand(args.tasks, args.methods, args.seeds, args.preset, args.overrides,
                   args.variant, args.demo_seeds, args.demos)
    options = _checked_options(args, specs)
    if args.storage and args.skip_recorded:
        raise GenilError("--skip-recorded is for a local grid; a study on --storage already skips its finished cells "
                         "(drop one of the two)")
    if args.launcher and not args.storage:
        raise GenilError("--launcher starts workers that share a study: give --storage URL (postgresql://... on a "
                         "cluster; `python -m genil db start` runs one on this machine)")
    if args.launcher:
        from genil.infra.progress import make_log
        from genil.runs.grid import grid_worker
        from genil.runs.launcher import Launch, launch_workers

        counts = launch_workers(grid_worker, (specs, options, args.storage, args.study_name, args.heartbeat),
                                Launch.from_args(args), make_log(quiet=False))
        if counts is not None:
            print(f"{len(counts)} workers ran {sum(counts)} of {len(specs)} cells of study {args.study_name!r} "
                  f"({', '.join(map(str, counts))})")
    elif args.storage:
        done = run_grid_distributed(specs, options, args.storage, args.study_name, heartbeat=args.heartbeat)
        print(f"this worker ran {done} of {len(specs)} cells of study {args.study_name!r}")
    else:
        _summarise_results(run_grid(specs, options, jobs=args.jobs))
    return 0


def cmd_leaderboard(args: argparse.Namespace) -> int:
    from genil.views.leaderboard import write_leaderboard

    print(write_leaderboard(args.results_dir, args.preset, seed=args.bootstrap_seed, unit=args.unit or "demonstrator"))
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from genil.views.comparison import write_comparison

    if args.plan is not None:
        from genil.views.analysis_plan import default_plan_path, load_plan
        from genil.views.plan_report import write_plan_report

        chosen = [f"--{name}" for name in ("a", "b", "metric", "unit") if getattr(args, name) is not None]
        if chosen:
            raise GenilError(f"compare --plan runs the plan's own comparisons, metrics and unit; drop {' '.join(chosen)} "
                             "(or leave out --plan for an exploratory comparison)")
        plan = load_plan(args.plan or default_plan_path(args.results_dir, args.preset or "smoke"))
        if args.preset is not None and args.preset != plan.preset:
            raise GenilError(f"the plan {plan.path} is for preset {plan.preset!r}, not --preset {args.preset}; a plan "
                             "names its own preset: drop --preset, or pass a plan of that preset")
        print(write_plan_report(plan, args.results_dir))
        return 0
    if args.a is None or args.b is None:
        raise GenilError("compare needs --a and --b (or --plan [PATH] to run the pre-specified analysis)")
    print(write_comparison(args.results_dir, args.preset or "smoke", args.a, args.b, metric=args.metric or "normalized_score",
                           seed=args.bootstrap_seed, unit=args.unit or "demonstrator"))
    return 0


def cmd_plan(args: argparse.Namespace) -> int:
    import numpy as np

    from genil.views.planner import plan_rows, plan_text
    from genil.views.reports import comparison_rows, unit_means

    if not 0.0 < args.power < 1.0 or not 0.0 < args.alpha < 1.0:
        raise GenilError(f"--power and --alpha must lie in (0, 1), got {args.power} and {args.alpha}")
    if args.a == args.b:
        raise GenilError(f"plan compares two methods; --a and --b are both {args.a!r}")
    rows, tasks, _ = comparison_rows(args.results_dir, args.preset, args.a, args.b, args.metric)
    table, m = plan_rows(unit_means(rows[np.isfinite(rows["value"])]), a=args.a, b=args.b, power=args.power,
                         alpha=args.alpha, seeds=args.seeds_per_demonstrator, tasks=tasks)
    command = ["python -m genil plan", "--preset", args.preset, "--a", args.a, "--b", args.b, "--metric", args.metric,
               "--power", f"{args.power:g}", "--alpha", f"{args.alpha:g}"]
    if args.seeds_per_demonstrator is not None:
        command += ["--seeds-per-demonstrator", str(args.seeds_per_demonstrator)]
    print(plan_text(table, m, a=args.a, b=args.b, metric=args.metric, power=args.power, alpha=args.alpha,
                    seeds=args.seeds_per_demonstrator, command=command))
    return 0


def cmd_db(args: argparse.Namespace) -> int:
    from genil.infra import db

    directory = args.dir or default_cache() / "postgres"
    if args.action == "stop":
        stopped = db.stop(directory)
        print(f"stopped the PostgreSQL server in {directory}" if stopped else f"no PostgreSQL server runs in {directory}",
              file=sys.stderr)
        return 0
    if args.database is not None:
        db.check_database_name(args.database)  # before a server starts that the error would leave running
    url = db.url(db.start(directory))
    if args.database:
        url = db.create_database(url, args.database)
    print(url)
    print(f"PostgreSQL runs in {directory} (this machine only) until `python -m genil db stop"
          + (f" --dir {directory}`" if args.dir else "`"), file=sys.stderr)
    return 0


def _compared(parser: argparse.ArgumentParser, *, required: bool, metric: str | None) -> None:
    """``--a``, ``--b`` and ``--metric`` (default: normalized_score): the two methods compared and on what.

    Free names (not the registry's): the table says which methods it has, and the error lists them."""
    parser.add_argument("--a", required=required, default=None, help="the method whose advantage is estimated (a - b)")
    parser.add_argument("--b", required=required, default=None, help="the method it is compared with")
    parser.add_argument("--metric", default=metric, help="the metric compared (default: normalized_score)")


def _add_run(sub) -> None:
    run = sub.add_parser("run", help="one (task, method, seed) run")
    add_tasks(run, "--task", required=True)
    add_methods(run, "--method", required=True)
    run.add_argument("--seed", type=RUN_SEED, default=0, help="run seed: fitting, PPO and evaluation (default: 0)")
    run.add_argument("--demo-seed", type=DEMONSTRATOR_SEED, default=None,
                     help="demonstrator seed (default: seed mod demos.n_demonstrators)")
    add_stage(run, "extrapolation")
    _policy_on_cpu(run)
    run.add_argument("--variant", default=None, help="label for the rows (default: 'default', or the changes the "
                     "method reads, as parsed: one label per configuration)")
    run.add_argument("--demos", default=None, metavar="NAME", help="learn from imported demo set NAME (see `demos import`)")
    _common(run)
    run.set_defaults(func=cmd_run)


def _add_grid(sub) -> None:
    grid = sub.add_parser("grid", help="every (task, method, seed) combination")
    add_tasks(grid, required=True)
    add_methods(grid, default=method_names(), help="(default: every registered method but the calibration rows)")
    grid.add_argument("--seeds", nargs="+", type=RUN_SEED, default=[0], help="run seeds (default: 0)")
    grid.add_argument("--demo-seeds", nargs="+", type=DEMONSTRATOR_SEED, default=None,
                      help="cross these demonstrator seeds with --seeds (default: seed s uses demonstrator "
                           "s mod demos.n_demonstrators)")
    add_stage(grid, "all")
    _policy_on_cpu(grid)
    grid.add_argument("--jobs", type=whole_number("--jobs", 1, 1024), default=1, help="local worker processes (default: 1)")
    grid.add_argument("--storage", default=None,
                      help="Optuna storage shared by many workers (sqlite:///grid.db, postgresql://..., journal:path)")
    grid.add_argument("--study-name", default="genil-grid", help="study name on --storage (default: genil-grid)")
    grid.add_argument("--heartbeat", type=float, default=30.0,
                      help="seconds between a running cell's heartbeats on --storage; 4 missed beats mark it failed "
                           "and another worker runs it again (default: 30)")
    add_launcher(grid)
    grid.add_argument("--skip-recorded", action="store_true",
                      help="leave out the cells whose rows are already in --results-dir (to resume without the cache "
                           "that made them; their demo sets must be the recorded ones: see `demos restore`)")
    grid.add_argument("--variant", default=None, help="label for the rows (default: per method, 'default' or the "
                      "changes it reads, as parsed)")
    grid.add_argument("--demos", default=None, metavar="NAME", help="learn from imported demo set NAME (see `demos import`)")
    _common(grid)
    grid.set_defaults(func=cmd_grid)


def _add_leaderboard(sub) -> None:
    board = sub.add_parser("leaderboard", help="regenerate results/<preset>/LEADERBOARD.md from that preset's tidy tables")
    board.add_argument("--bootstrap-seed", type=RUN_SEED, default=0, help="seeds the bootstraps of --unit run (default: 0)")
    _unit(board)
    _view(board)
    board.set_defaults(func=cmd_leaderboard)


def _add_compare(sub) -> None:
    compare = sub.add_parser("compare", help="statistical comparison of two methods (exploratory), or --plan")
    _compared(compare, required=False, metric=None)
    compare.add_argument("--bootstrap-seed", type=RUN_SEED, default=0, help="seeds the bootstraps of --unit run (default: 0)")
    compare.add_argument("--plan", nargs="?", const="", default=None, type=lambda text: Path(text) if text else "",
                         metavar="PATH", help="run the pre-specified analysis in PATH (default: "
                                              "<results-dir>/<preset>/analysis.toml) and write its one report")
    _unit(compare)
    _view(compare)
    compare.set_defaults(func=cmd_compare, preset=None)  # None: smoke, or with --plan the plan's own preset


def _add_plan(sub) -> None:
    plan = sub.add_parser("plan", help="demonstrators a paired comparison needs, from the existing rows as a pilot")
    _compared(plan, required=True, metric="normalized_score")
    plan.add_argument("--power", type=float, default=0.8, help="power asked for (default: 0.8)")
    plan.add_argument("--alpha", type=float, default=0.05, help="family-wise level before Holm (default: 0.05)")
    plan.add_argument("--seeds-per-demonstrator", type=whole_number("--seeds-per-demonstrator", 1, 10**6), default=None,
                      help="seeds per demonstrator of the planned run (default: the pilot's)")
    _view(plan)
    plan.set_defaults(func=cmd_plan)


def cmd_config(args: argparse.Namespace) -> int:
    from genil.configuration.listing import config_table
    from genil.methods.registry import resolve_config

    print(config_table(resolve_config(args.preset, args.task, args.overrides)))
    return 0


def _add_config(sub) -> None:
    config = sub.add_parser("config", help="every config field of a preset on a task: type, default, preset value, meaning")
    add_tasks(config, "--task", required=True)
    add_preset(config)
    add_overrides(config, help="show the config with this field changed, e.g. --set genetic.crossover_step=5 (repeatable)")
    config.set_defaults(func=cmd_config)


def cmd_verdicts(args: argparse.Namespace) -> int:
    from genil.views.verdicts import verdict_table, write_block

    print(verdict_table(args.reports) if args.write is None else write_block(args.write, args.reports), end="")
    return 0


def _add_verdicts(sub) -> None:
    verdicts = sub.add_parser("verdicts", help="the decided results in one table, from plan reports' CSVs")
    verdicts.add_argument("reports", nargs="+", type=Path, metavar="CSV",
                          help="the CSV `compare --plan` writes beside its report, e.g. "
                               "results/confirmatory/small/analysis_confirmatory.csv")
    verdicts.add_argument("--write", type=Path, default=None, metavar="FILE",
                          help="also put the table between FILE's verdict markers (README.md)")
    verdicts.set_defaults(func=cmd_verdicts)


def _add_db(sub) -> None:
    database = sub.add_parser("db", help="a local PostgreSQL server (pgserver) to try many workers on one machine")
    database.add_argument("action", choices=("start", "stop"), help="start the server (printing its URL) or stop it")
    database.add_argument("--dir", type=Path, default=None,
                          help="data directory (default: $GENIL_CACHE_DIR/postgres or ~/.cache/genil-bench/postgres)")
    database.add_argument("--database", default=None, help="create this database if missing and print its URL")
    database.set_defaults(func=cmd_db)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="python -m genil", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    add_demos(sub)
    _add_run(sub)
    _add_grid(sub)
    _add_leaderboard(sub)
    _add_compare(sub)
    _add_plan(sub)
    _add_config(sub)
    _add_verdicts(sub)
    _add_db(sub)
    return parser


def guarded(func: Callable[[], int]) -> int:
    """Run ``func``; user errors become one line on stderr and exit status 2."""
    try:
        return func()
    except GenilError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; finished stages are kept and the run resumes where it stopped", file=sys.stderr)
        return 130


def main(argv: Sequence[str] | None = None) -> int:
    def run() -> int:
        args = build_parser().parse_args(argv)
        if getattr(args, "cache_dir", "unset") is None:
            args.cache_dir = default_cache()
        if hasattr(args, "device"):
            from genil.infra.devices import select_device

            select_device(args.device)  # before any work: `cuda` without a GPU is one error line
        if hasattr(args, "torch_threads"):
            import torch

            torch.set_num_threads(max(1, args.torch_threads))
        return args.func(args)

    return guarded(run)
