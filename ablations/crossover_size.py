"""``python -m ablations.crossover_size``: GenIL against the GA's crossover step size (the paper's Figure 4).

Runs GenIL once per (task, step K, seed) with the override
``genetic.crossover_step=K`` through the run grid (cached by content and
resumable: a finished cell is skipped, a killed one resumes), so its tidy
rows land in ``results/<preset>/runs.parquet`` under variant
``genetic.crossover_step=K``; then draws Figure 4 from those rows. With no
options: HalfCheetah, steps 1 3 9 27, seeds 0 1 2, preset ``smoke``, a few
minutes on 2 cores (the demonstrator is trained once and cached).
"""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

from genil.arguments import Parser, add_run_options, add_stage, add_tasks, default_cache
from genil.cli import guarded
from genil.grid import GridOptions, expand, run_grid
from genil.runner import RunSpec
from paper_figures import figure4

DEFAULT_STEPS = (1, 3, 9, 27)


def specs(tasks: Sequence[str], steps: Sequence[int], seeds: Sequence[int], preset: str) -> list[RunSpec]:
    """GenIL cells of the grid: one override and variant ``genetic.crossover_step=K`` per step."""
    return [spec for step in steps
            for spec in expand(tasks, [figure4.METHOD], seeds, preset, [figure4.variant(step)], figure4.variant(step))]


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="python -m ablations.crossover_size", description=__doc__.splitlines()[0])
    add_tasks(parser, default=["halfcheetah"])
    parser.add_argument("--steps", nargs="+", type=int, default=list(DEFAULT_STEPS), help="crossover step sizes K")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    add_stage(parser, "all")  # Figure 4 needs the policy stage
    parser.add_argument("--jobs", type=int, default=1, help="local worker processes (default: 1)")
    parser.add_argument("--out", type=Path, default=None, help="Figure 4 folder (default: paper_figures/<preset>/)")
    add_run_options(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    def run() -> int:
        import torch

        args = build_parser().parse_args(argv)
        torch.set_num_threads(max(1, args.torch_threads))
        cells = specs(args.tasks, args.steps, args.seeds, args.preset)
        options = GridOptions(stage=args.stage, results_dir=args.results_dir, cache_dir=args.cache_dir or default_cache(),
                              torch_threads=args.torch_threads, command=shlex.join(sys.argv), quiet=args.quiet)
        run_grid(cells, options, jobs=args.jobs)
        if args.stage == "extrapolation":
            print(f"ran {len(cells)} cells; Figure 4 needs the policy stage (--stage policy or all)")
            return 0
        summary = figure4.per_seed(args.results_dir, args.preset, tasks=args.tasks, steps=args.steps)
        table = summary.groupby(["task", "step"]).agg(
            seeds=("seed", "size"), mean_return=("mean_return", "mean"), sd_across_seeds=("mean_return", "std"),
            mean_model_std=("model_std", "mean"),
        )
        print(table.to_string(float_format="%.2f"))
        out = args.out or Path("paper_figures") / args.preset
        for path in figure4.draw(args.results_dir, args.preset, out, tasks=args.tasks, steps=args.steps):
            print(path)
        return 0

    return guarded(run)


if __name__ == "__main__":
    sys.exit(main())
