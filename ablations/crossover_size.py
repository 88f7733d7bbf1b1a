"""``python -m ablations.crossover_size``: GenIL against the GA's crossover step size (the paper's Figure 4).

Runs GenIL once per (task, step K, seed) with the override
``genetic.crossover_step=K`` through the run grid (cached by content and
resumable: a finished cell is skipped, a killed one resumes), so its tidy
rows land in ``results/<preset>/runs.parquet`` under variant
``genetic.crossover_step=K`` and its step in ``parameters.parquet`` (a typed
column); then prints the per-step summary of those rows (:func:`per_seed`).
``--set`` adds other overrides to every step (their fields become columns of
the summary, so different settings are never averaged together). Figure 4 is drawn from the same rows by ``python -m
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
from genil.cli.arguments import (
    DEMONSTRATOR_SEED,
    Parser,
    add_overrides,
    add_run_options,
    add_stage,
    add_tasks,
    default_cache,
    whole_number,
)
from genil.infra.errors import DataError
from genil.infra.results import PARAMETERS_FILE, UNIT, describe_available, read_parameters, table_path, with_parameters
from genil.runs.variants import variant_label
from genil.views.reports import load_metric

if TYPE_CHECKING:
    from genil.runs.run_spec import RunSpec

DEFAULT_STEPS = (1, 3, 9, 27)
FIELD = "genetic.crossover_step"
METHOD = "genil"
METRIC = "return_mean"


def specs(tasks: Sequence[str], steps: Sequence[int], seeds: Sequence[int], preset: str,
          overrides: Sequence[str] = (), demo_seeds: Sequence[int] | None = None) -> list[RunSpec]:
    """GenIL cells of the grid: per step the override ``genetic.crossover_step=K`` plus ``overrides`` (given to
    every step; together they are the rows' variant label; :func:`per_seed` reads K from the runs' parameter
    column). ``demo_seeds``: demonstrators crossed with ``seeds`` (None: seed s on demonstrator s mod n)."""
    from genil.runs.grid import (  # here, not at the top: Figure 4 imports this module and must not import torch
        check_unique,
        expand,
    )

    check_unique("--steps", steps)
    cells: list[RunSpec] = []
    for step in steps:
        changes = [f"{FIELD}={step}", *overrides]
        cells += expand(tasks, [METHOD], seeds, preset, changes, variant_label(changes), demo_seeds=demo_seeds)
    return cells


def per_seed(results_dir: Path, preset: str, *, tasks: Sequence[str] | None = None,
             steps: Sequence[int] | None = None) -> pd.DataFrame:
    """One row per (task, step, other parameters, demonstrator, seed) unit: ``mean_return`` and ``model_std``
    (ddof=1) over PPO models, ``n_models``.

    The step is the runs' ``genetic.crossover_step`` parameter column (:data:`genil.infra.results.PARAMETERS_FILE`);
    any other field the same runs set (e.g. a ``--set`` given to every step) is a column of its own, so runs of
    different settings are never averaged together."""
    rows = load_metric(results_dir, preset, METRIC, tasks=tasks, methods=[METHOD], variant=None)
    rows = with_parameters(rows, read_parameters(table_path(results_dir, preset, PARAMETERS_FILE)))
    rows = rows[rows[FIELD].notna()].copy() if FIELD in rows.columns else rows.iloc[:0]
    if rows.empty:
        raise DataError(f"no {METHOD!r} runs with {FIELD} set in preset {preset!r}; "
                        f"run `python -m ablations.crossover_size --preset {preset}` first")
    rows["step"] = rows[FIELD].astype(int)
    missing = sorted(set(steps or ()) - set(rows["step"]))
    if missing:
        present = "; ".join(f"{t}: {sorted(map(int, g['step'].unique()))}" for t, g in rows.groupby("task"))
        raise DataError(f"no {METHOD!r} results for crossover step(s) {missing} in preset {preset!r}; "
                        f"steps present: {present} (tasks and methods with rows: {describe_available(rows)})")
    if steps:
        rows = rows[rows["step"].isin(steps)]
    others = [c for c in rows.columns if "." in c and c != FIELD and rows[c].notna().any()]
    grouped = rows.groupby(["task", "step", *others, *UNIT], dropna=False)["value"]
    return grouped.agg(mean_return="mean", model_std="std", n_models="size").reset_index()


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="python -m ablations.crossover_size", description=__doc__.splitlines()[0])
    add_tasks(parser, default=["halfcheetah"])
    parser.add_argument("--steps", nargs="+", type=whole_number("a crossover step", 1), default=list(DEFAULT_STEPS),
                        help="crossover step sizes K, each once")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--demo-seeds", nargs="+", type=DEMONSTRATOR_SEED, default=None,
                        help="cross these demonstrator seeds with --seeds (default: seed s uses demonstrator "
                             "s mod demos.n_demonstrators)")
    add_stage(parser, "all")  # Figure 4 needs the policy stage
    parser.add_argument("--jobs", type=whole_number("--jobs", 1, 1024), default=1, help="local worker processes (default: 1)")
    add_overrides(parser, "another config override for every step, e.g. --set policy.n_models=3 (repeatable)")
    add_run_options(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    def run() -> int:
        import torch

        from genil.runs.grid import GridOptions, run_grid

        args = build_parser().parse_args(argv)
        torch.set_num_threads(max(1, args.torch_threads))
        cells = specs(args.tasks, args.steps, args.seeds, args.preset, args.overrides, args.demo_seeds)
        options = GridOptions(stage=args.stage, results_dir=args.results_dir, cache_dir=args.cache_dir or default_cache(),
                              torch_threads=args.torch_threads, command=shlex.join(sys.argv), quiet=args.quiet)
        run_grid(cells, options, jobs=args.jobs)
        if args.stage == "extrapolation":
            print(f"ran {len(cells)} cells; Figure 4 needs the policy stage (--stage policy or all)")
            return 0
        summary = per_seed(args.results_dir, args.preset, tasks=args.tasks, steps=args.steps)
        others = [c for c in summary.columns if "." in c]  # fields set beside the step (see per_seed)
        table = summary.groupby(["task", "step", *others], dropna=False).agg(
            seeds=("seed", "size"), mean_return=("mean_return", "mean"), sd_across_seeds=("mean_return", "std"),
            mean_model_std=("model_std", "mean"),
        )
        print(table.to_string(float_format="%.2f"))
        print(f"Figure 4: python -m paper_figures figure4 --preset {args.preset} --results-dir {shlex.quote(str(args.results_dir))}")
        return 0

    return guarded(run)


if __name__ == "__main__":
    sys.exit(main())
