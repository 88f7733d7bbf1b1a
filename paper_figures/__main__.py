"""``python -m paper_figures table1|figure3|figure4|figure5|demonstrators|all --preset P``: the paper's outputs from the tidy tables."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from genil.cli import guarded
from genil.cli.arguments import Parser, add_preset
from genil.infra.errors import DataError
from genil.infra.store import DEFAULT_RESULTS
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


def _figures(args: argparse.Namespace, results_dir: Path, out: Path, common: dict) -> list[Path]:
    """The figures ``args.what`` asks for from one results folder."""
    paths: list[Path] = []
    if args.what in ("figure3", "all"):
        paths += figure3.draw(results_dir, args.preset, out, methods=args.methods, **common)
    # Outputs that need their own runs (an ablation, the policy stage, the demonstrator report): `all`
    # skips them when absent.
    optional = {
        "figure4": lambda: figure4.draw(results_dir, args.preset, out, steps=args.steps, **common),
        "figure5": lambda: figure5.draw(results_dir, args.preset, out, methods=args.methods, **common),
        "demonstrators": lambda: demonstrators.draw(results_dir, args.preset, out, **common),
    }
    for name, draw in optional.items():
        if args.what == name:
            paths += draw()
        elif args.what == "all":
            try:
                paths += draw()
            except DataError as error:
                print(f"{name} skipped: {error}", file=sys.stderr)
    return paths


def main(argv: Sequence[str] | None = None) -> int:
    def run() -> int:
        args = build_parser().parse_args(argv)
        out = args.out or Path("paper_figures") / args.preset
        common = dict(tasks=args.tasks)
        paths: list[Path] = []
        if args.what in ("table1", "all"):
            paths += table1.write(args.results_dir, args.preset, out, methods=args.methods, **common)
        for results_dir in args.results_dir:
            paths += _figures(args, Path(results_dir), out, common)
        for path in paths:
            print(path)
        return 0

    return guarded(run)


if __name__ == "__main__":
    sys.exit(main())
