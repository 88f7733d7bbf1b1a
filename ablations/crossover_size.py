"""``python -m ablations.crossover_size``: GenIL against the GA's crossover step size (the paper's Figure 4).

Runs GenIL once per (task, step K, seed) with the override
``genetic.crossover_step=K`` through the run grid (cached by content and
resumable: a finished cell is skipped, a killed one resumes), so its tidy
rows land in ``results/<preset>/runs.parquet`` under variant
``genetic.crossover_step=K``; then prints the per-step summary of those rows
(:func:`per_seed`). Figure 4 is drawn from the same rows by ``python -m
paper_figures figure4``. With no options: HalfCheetah, steps 1 3 9 27, seeds
0 1 2, preset ``smoke``, a few minutes on 2 cores (the demonstrator is trained
once and cached).
"""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import pandas as pd

from genil.cli import guarded
from genil.configuration.arguments import Parser, add_run_options, add_stage, add_tasks, default_cache
from genil.configuration.variants import variant_label
from genil.infra.errors import DataError
from genil.infra.results import UNIT, describe_available
from genil.views.reports import load_metric

if TYPE_CHECKING:
    from genil.pipeline.run_spec import RunSpec

DEFAULT_STEPS = (1, 3, 9, 27)
FIELD = "genetic.crossover_step"
METHOD = "genil"
METRIC = "return_mean"


def specs(tasks: Sequence[str], steps: Sequence[int], seeds: Sequence[int], preset: str) -> list[RunSpec]:
    """GenIL cells of the grid: per step the override ``genetic.crossover_step=K``, which is also its rows' variant
    label (:func:`per_seed` reads K back from it)."""
    from genil.pipeline.grid import (
        expand,  # here, not at the top: Figure 4 imports this module and must not import torch
    )

    cells: list[RunSpec] = []
    for step in steps:
        overrides = [f"{FIELD}={step}"]
        cells += expand(tasks, [METHOD], seeds, preset, overrides, variant_label(overrides))
    return cells


def per_seed(results_dir: Path, preset: str, *, tasks: Sequence[str] | None = None,
             steps: Sequence[int] | None = None) -> pd.DataFrame:
    """One row per (task, step, demonstrator, seed) unit: ``mean_return`` and ``model_std`` (ddof=1) over PPO
    models, ``n_models``."""
    rows = load_metric(results_dir, preset, METRIC, tasks=tasks, methods=[METHOD], variant=None)
    prefix = f"{FIELD}="
    rows = rows[rows["variant"].str.startswith(prefix)].copy()
    if rows.empty:
        raise DataError(f"no {prefix}K variants of {METHOD!r} in preset {preset!r}; "
                        f"run `python -m ablations.crossover_size --preset {preset}` first")
    rows["step"] = rows["variant"].str.removeprefix(prefix).astype(int)
    missing = sorted(set(steps or ()) - set(rows["step"]))
    if missing:
        present = "; ".join(f"{t}: {sorted(map(int, g['step'].unique()))}" for t, g in rows.groupby("task"))
        raise DataError(f"no {METHOD!r} results for crossover step(s) {missing} in preset {preset!r}; "
                        f"steps present: {present} (tasks and methods with rows: {describe_available(rows)})")
    if steps:
        rows = rows[rows["step"].isin(steps)]
    grouped = rows.groupby(["task", "step", *UNIT])["value"]
    return grouped.agg(mean_return="mean", model_std="std", n_models="size").reset_index()


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="python -m ablations.crossover_size", description=__doc__.splitlines()[0])
    add_tasks(parser, default=["halfcheetah"])
    parser.add_argument("--steps", nargs="+", type=int, default=list(DEFAULT_STEPS), help="crossover step sizes K")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    add_stage(parser, "all")  # Figure 4 needs the policy stage
    parser.add_argument("--jobs", type=int, default=1, help="local worker processes (default: 1)")
    add_run_options(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    def run() -> int:
        import torch

        from genil.pipeline.grid import GridOptions, run_grid

        args = build_parser().parse_args(argv)
        torch.set_num_threads(max(1, args.torch_threads))
        cells = specs(args.tasks, args.steps, args.seeds, args.preset)
        options = GridOptions(stage=args.stage, results_dir=args.results_dir, cache_dir=args.cache_dir or default_cache(),
                              torch_threads=args.torch_threads, command=shlex.join(sys.argv), quiet=args.quiet)
        run_grid(cells, options, jobs=args.jobs)
        if args.stage == "extrapolation":
            print(f"ran {len(cells)} cells; Figure 4 needs the policy stage (--stage policy or all)")
            return 0
        summary = per_seed(args.results_dir, args.preset, tasks=args.tasks, steps=args.steps)
        table = summary.groupby(["task", "step"]).agg(
            seeds=("seed", "size"), mean_return=("mean_return", "mean"), sd_across_seeds=("mean_return", "std"),
            mean_model_std=("model_std", "mean"),
        )
        print(table.to_string(float_format="%.2f"))
        print(f"Figure 4: python -m paper_figures figure4 --preset {args.preset} --results-dir {args.results_dir}")
        return 0

    return guarded(run)


if __name__ == "__main__":
    sys.exit(main())
