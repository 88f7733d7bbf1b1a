"""``python -m ablations.policy_settings``: policy-stage settings compared over the same (demonstrator, seed) units.

Every setting runs the same methods on the same units; the learned reward of
a unit is the same under every setting (the fit depends only on the demos,
the reward-learning config and the seed), so what differs is PPO on it:

* ``obs-norm``: ``VecNormalize`` on the policy's observations, outside the
  learned reward (the ``small``/``paper`` MuJoCo default), ``return_std`` scaling;
* ``no-obs-norm``: raw observations, ``return_std`` scaling;
* ``step-std-clip``: raw observations and the T-REX reference wrapper's
  per-step scaling (learned rewards only, so the oracle does not run it);
* ``fast-307k``: the ``small`` MuJoCo policy stage's quick PPO (4 envs x 256
  steps per update, gamma 0.98, lambda 0.92, initial log-std -1) for 300
  updates (307k steps), observations normalised;
* ``demonstrator-ppo-<N>k``: the demonstrators' PPO (SB3's defaults, 4 envs x
  512 steps per update) for N thousand steps, observations normalised; with
  ``-scaled`` the oracle's true reward is scaled as ``VecNormalize`` scales it
  (``policy.scale_true_reward``), as the demonstrators were trained. These
  four ran the policy stage on ``ppo.backend=numpy``.

Each setting states every field it compares, not only its change from the
preset, so its rows keep their meaning when a preset's default changes. Rows
are labelled by the setting's name, recorded with its configuration in the
variant registry like any ``--variant``.

Rows go to ``<results-dir>/<preset>/runs.parquet`` (default results dir:
``results/<preset>/policy_settings``, apart from the main table), and
``<results-dir>/summary.md`` gives per task, method and setting the mean and
sample sd over units of the true return and the demonstrator-normalised score, and
the score's interquartile mean (IQM) over units.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

from genil.cli import guarded
from genil.cli.arguments import (
    DEFAULT_RESULTS,
    Parser,
    add_cache_dir,
    add_methods,
    add_preset,
    add_quiet,
    add_results_dir,
    add_tasks,
    default_cache,
)
from genil.estimators.stats import iqm
from genil.infra.results import UNIT, load_runs
from genil.infra.store import write_text
from genil.runs.grid import GridOptions, expand, run_grid
from genil.runs.variants import variant_label
from genil.views.reports import fmt, markdown_table, order_methods, order_tasks, provenance, unit_means

_DEMONSTRATOR_PPO = ("policy.n_envs=4", "policy.ppo.n_steps=512", "policy.ppo.gamma=0.99", "policy.ppo.gae_lambda=0.95",
                     "policy.ppo.log_std_init=0.0")
_FAST_PPO = ("policy.n_envs=4", "policy.ppo.n_steps=256", "policy.ppo.gamma=0.98", "policy.ppo.gae_lambda=0.92",
             "policy.ppo.log_std_init=-1.0")
_OBS_NORM = ("policy.normalize_observations=true", "policy.reward_scaling=return_std")
_NUMPY = "policy.ppo.backend=numpy"  # the candidates below were measured with it
SETTINGS: dict[str, tuple[str, ...]] = {
    "obs-norm": _OBS_NORM,
    "no-obs-norm": ("policy.normalize_observations=false", "policy.reward_scaling=return_std"),
    "step-std-clip": ("policy.normalize_observations=false", "policy.reward_scaling=step_std_clip"),
    "fast-307k": (*_FAST_PPO, "policy.updates=300", *_OBS_NORM, "policy.scale_true_reward=false", _NUMPY),
    "demonstrator-ppo-246k": (*_DEMONSTRATOR_PPO, "policy.updates=120", *_OBS_NORM, "policy.scale_true_reward=false",
                              _NUMPY),
    "demonstrator-ppo-246k-scaled": (*_DEMONSTRATOR_PPO, "policy.updates=120", *_OBS_NORM,
                                     "policy.scale_true_reward=true", _NUMPY),
    "demonstrator-ppo-369k-scaled": (*_DEMONSTRATOR_PPO, "policy.updates=180", *_OBS_NORM,
                                     "policy.scale_true_reward=true", _NUMPY),
}
DEFAULT_SETTINGS = ("obs-norm", "no-obs-norm", "step-std-clip")
LEARNED_REWARD_ONLY = {"step-std-clip"}
METRICS = ("return_mean", "normalized_score")


def label(setting: str) -> str:
    """The variant label of a setting's rows: its name, as ``python -m genil grid --variant NAME`` gives it."""
    return variant_label(SETTINGS[setting], given=setting)


def summary(results_dir: Path, preset: str) -> str:
    """Per (task, method, setting): mean ± sd over units of each of :data:`METRICS`; returns the Markdown."""
    runs = load_runs(results_dir, preset, variant=None)
    policy = runs[(runs["stage"] == "policy") & runs["metric"].isin(METRICS)]
    names = {label(s): s for s in SETTINGS}
    lines = []
    for task in order_tasks(policy["task"]):
        for method in order_methods(policy.loc[policy["task"] == task, "method"]):
            for variant, setting in names.items():
                mine = policy[(policy["task"] == task) & (policy["method"] == method) & (policy["variant"] == variant)]
                if mine.empty:
                    continue
                cells = []
                for metric in METRICS:
                    values = unit_means(mine[mine["metric"] == metric])["value"]
                    cells += [f"{fmt(values.mean(), 3)} ± {fmt(values.std(ddof=1), 3)}"]
                cells.append(fmt(iqm(values), 3))  # of the last metric, the normalised score
                units = len(mine[list(UNIT)].drop_duplicates())
                lines.append([task, f"`{method}`", setting, str(units), *cells])
    header = ["task", "method", "setting", "units", "true return (mean ± sd)", "normalised score (mean ± sd)",
              "normalised score IQM"]
    text = "\n".join([
        f"# Policy-stage settings (preset `{preset}`)",
        "",
        f"Regenerated by `python -m ablations.policy_settings --preset {preset} --results-dir {shlex.quote(str(results_dir))} ...` from "
        f"`{Path(results_dir) / preset / 'runs.parquet'}` ({provenance(policy)}). Unit: one (demonstrator, seed) run, "
        "its value the mean over its PPO models; sd over units (ddof=1).",
        "",
        *(f"- `{s}`: {', '.join(f'`{o}`' for o in SETTINGS[s])}" for s in SETTINGS),
        "",
        markdown_table(header, lines, "lllrrrr"),
    ])
    write_text(Path(results_dir) / "summary.md", text)
    return text


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="python -m ablations.policy_settings", description=__doc__.splitlines()[0])
    add_tasks(parser, default=["halfcheetah", "hopper"])
    add_methods(parser, default=["genil", "oracle"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--settings", nargs="+", choices=list(SETTINGS), default=list(DEFAULT_SETTINGS))
    add_preset(parser, "small")
    parser.add_argument("--jobs", type=int, default=1)
    add_results_dir(parser, None, "where the rows go (default: results/<preset>/policy_settings)")
    add_cache_dir(parser)
    add_quiet(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    def run() -> int:
        import torch

        args = build_parser().parse_args(argv)
        results_dir = args.results_dir or DEFAULT_RESULTS / args.preset / "policy_settings"
        options = GridOptions(stage="all", results_dir=results_dir, cache_dir=args.cache_dir or default_cache(),
                              command=shlex.join(sys.argv), quiet=args.quiet)
        torch.set_num_threads(1)  # one thread per PPO process is fastest for MLP policies
        for setting in args.settings:
            methods = [m for m in args.methods if not (setting in LEARNED_REWARD_ONLY and m == "oracle")]
            if methods:
                specs = expand(args.tasks, methods, args.seeds, args.preset, SETTINGS[setting], label(setting))
                run_grid(specs, options, jobs=args.jobs)
        print(summary(results_dir, args.preset))
        return 0

    return guarded(run)


if __name__ == "__main__":
    sys.exit(main())
