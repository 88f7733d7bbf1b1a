"""``python -m paper_figures table1|figure3|figure4|figure5|demonstrators|all --preset P``: the paper's outputs from the tidy tables."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from genil.cli import guarded
from genil.cli.arguments import Parser, add_preset
from genil.infra.errors import DataError
from genil.infra.results import DEMONSTRATORS_FILE, POINTS_FILE, RUNS_FILE, read_table, table_path
from genil.infra.store import DEFAULT_RESULTS
from genil.rl.curves import CURVE_MAP_FILE
from paper_figures import demonstrators, figure3, figure4, figure5, table1

OUTPUTS = ("table1", "figure3", "figure4", "figure5", "demonstrators", "all")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="python -m paper_figures", description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=OUTPUTS, help="which output (all: every one the results support)")
    add_preset(parser)
    parser.add_argument("--results-dir", type=Path, nargs="+", default=[DEFAULT_RESULTS],
                        help="tidy results tables (default: results/); several: table1 joins their tasks (each "
                             "task from one folder), the figures are drawn from each in turn")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: paper_figures/<preset>/)")
    # Not checked against the registries: the tables say what exists, and the error lists it.
    parser.add_argument("--tasks", nargs="+", default=None, help="only these tasks (default: every task with results)")
    parser.add_argument("--methods", nargs="+", default=None, help="table1, figure3, figure5: only these methods (default: all)")
    parser.add_argument("--steps", nargs="+", type=int, default=None, help="figure4: only these crossover steps")
    return parser


# The table each figure is drawn from: with several results folders, a listed task is drawn from those holding it.
SOURCES = {"figure3": POINTS_FILE, "figure4": RUNS_FILE, "figure5": CURVE_MAP_FILE, "demonstrators": DEMONSTRATORS_FILE}
OPTIONAL = ("figure4", "figure5", "demonstrators")  # they need their own runs; `all` skips them when absent


def _draw(name: str, args: argparse.Namespace, results_dir: Path, out: Path, tasks: Sequence[str] | None) -> list[Path]:
    if name == "figure3":
        return figure3.draw(results_dir, args.preset, out, methods=args.methods, tasks=tasks)
    if name == "figure4":
        return figure4.draw(results_dir, args.preset, out, steps=args.steps, tasks=tasks)
    if name == "figure5":
        return figure5.draw(results_dir, args.preset, out, methods=args.methods, tasks=tasks)
    return demonstrators.draw(results_dir, args.preset, out, tasks=tasks)


def _tasks_in(results_dir: Path, preset: str, name: str) -> set[str]:
    """The tasks holding rows of ``preset`` in the table figure ``name`` is drawn from."""
    return set(read_table(table_path(results_dir, preset, SOURCES[name]), ("task",))["task"].dropna())


def _figures(args: argparse.Namespace, out: Path) -> list[Path]:
    """The figures ``args.what`` asks for, from each results folder in turn."""
    names = list(SOURCES) if args.what == "all" else [args.what] if args.what in SOURCES else []
    several = len(args.results_dir) > 1 and args.tasks
    paths: list[Path] = []
    drawn: set[str] = set()
    for results_dir in map(Path, args.results_dir):
        for name in names:
            tasks = [t for t in args.tasks if t in _tasks_in(results_dir, args.preset, name)] if several else args.tasks
            if several and not tasks:
                continue
            try:
                paths += _draw(name, args, results_dir, out, tasks)
                drawn |= set(tasks or ())
            except DataError as error:
                if args.what != "all" or name not in OPTIONAL:
                    raise
                print(f"{name} skipped: {error}", file=sys.stderr)
    nowhere = [t for t in args.tasks or () if t not in drawn] if several and names else []
    if nowhere:
        raise DataError(f"--tasks {' '.join(nowhere)}: no rows of preset {args.preset!r} for {args.what} in any of "
                        f"{', '.join(map(str, args.results_dir))}")
    return paths


def main(argv: Sequence[str] | None = None) -> int:
    def run() -> int:
        args = build_parser().parse_args(argv)
        out = args.out or Path("paper_figures") / args.preset
        paths: list[Path] = []
        if args.what in ("table1", "all"):
            paths += table1.write(args.results_dir, args.preset, out, methods=args.methods, tasks=args.tasks)
        paths += _figures(args, out)
        for path in paths:
            print(path)
        return 0

    return guarded(run)


if __name__ == "__main__":
    sys.exit(main())
