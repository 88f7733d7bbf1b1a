"""``python -m paper_figures table1|figure3|figure4|figure5|demonstrators|all --preset P``: the paper's outputs from the tidy tables."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from genil.cli import guarded
from genil.cli.arguments import Parser, add_preset, add_results_dir
from genil.infra.errors import DataError
from paper_figures import demonstrators, figure3, figure4, figure5, table1

OUTPUTS = ("table1", "figure3", "figure4", "figure5", "demonstrators", "all")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="python -m paper_figures", description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=OUTPUTS, help="which output (all: every one the results support)")
    add_preset(parser)
    add_results_dir(parser)
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: paper_figures/<preset>/)")
    # Not checked against the registries: the tables say what exists, and the error lists it.
    parser.add_argument("--tasks", nargs="+", default=None, help="only these tasks (default: every task with results)")
    parser.add_argument("--methods", nargs="+", default=None, help="table1, figure3, figure5: only these methods (default: all)")
    parser.add_argument("--steps", nargs="+", type=int, default=None, help="figure4: only these crossover steps")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    def run() -> int:
        args = build_parser().parse_args(argv)
        out = args.out or Path("paper_figures") / args.preset
        common = dict(tasks=args.tasks)
        paths: list[Path] = []
        if args.what in ("table1", "all"):
            paths += table1.write(args.results_dir, args.preset, out, methods=args.methods, **common)
        if args.what in ("figure3", "all"):
            paths += figure3.draw(args.results_dir, args.preset, out, methods=args.methods, **common)
        # Outputs that need their own runs (an ablation, the policy stage, the demonstrator report): `all`
        # skips them when absent.
        optional = {
            "figure4": lambda: figure4.draw(args.results_dir, args.preset, out, steps=args.steps, **common),
            "figure5": lambda: figure5.draw(args.results_dir, args.preset, out, methods=args.methods, **common),
            "demonstrators": lambda: demonstrators.draw(args.results_dir, args.preset, out, **common),
        }
        for name, draw in optional.items():
            if args.what == name:
                paths += draw()
            elif args.what == "all":
                try:
                    paths += draw()
                except DataError as error:
                    print(f"{name} skipped: {error}", file=sys.stderr)
        for path in paths:
            print(path)
        return 0

    return guarded(run)


if __name__ == "__main__":
    sys.exit(main())
