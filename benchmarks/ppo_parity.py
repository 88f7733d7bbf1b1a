"""Does ``ppo.backend=numpy`` learn as SB3's PPO does? The parity report, ``benchmarks/ppo_parity.md``.

The two arms are demonstrators: the ``small`` MuJoCo demonstrator config (SB3's
PPO defaults, 4 envs x 512 steps per update, ``VecNormalize``, 240 updates,
491,520 steps), trained on the true reward with the same demonstrator seeds,
once with ``demos.ppo.backend=sb3`` (the preset; rows in
``results/confirmatory/small/demonstrators.parquet``) and once with ``numpy`` (rows in
``benchmarks/ppo_parity/small/demonstrators.parquet``):

    python -m genil demos --task TASK --preset small --demo-seeds 5 6 7 8 9 \\
        --set demos.ppo.backend=numpy --results-dir benchmarks/ppo_parity

A demonstrator records one stochastic-policy episode's true return at every
checkpoint. The learning curve is read at 25 %, 50 % and 100 % of the budget
(checkpoints 60, 120 and 240) and as the mean over all 25 checkpoints.

Criterion, fixed before the numpy arm was run: at every point of both tasks,
the numpy arm's mean over its demonstrators lies inside the 95 % t-interval
of the SB3 arm's mean over the same demonstrator seeds. Shown beside it: the
paired difference (numpy - SB3, same seed) with its 95 % t-interval, and the
SB3 arm over all its demonstrators.

Run: ``python benchmarks/ppo_parity.py`` (writes the report; exit 1 when parity fails).

Hopper failed the criterion on its first 5 seeds; what follows, also fixed before any of its rows, is
:data:`FOLLOW_UP`.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from genil.estimators.nested import t_interval  # noqa: E402
from genil.infra.store import write_text  # noqa: E402
from genil.views.reports import fmt, markdown_table  # noqa: E402

SB3_TABLE = ROOT / "results" / "confirmatory" / "small" / "demonstrators.parquet"
NUMPY_TABLE = ROOT / "benchmarks" / "ppo_parity" / "small" / "demonstrators.parquet"
REPORT = ROOT / "benchmarks" / "ppo_parity.md"
TASKS = ("halfcheetah", "hopper")
FOLLOW_UP = ("Hopper failed on seeds 5-9 (two of its five numpy demonstrators stalled near a return of 900). "
             "Fixed before any further row: a second sample, numpy on Hopper seeds 10-19 against the SB3 "
             "demonstrators of the same seeds, must pass the same criterion on its own and on all 15 seeds "
             "together before Hopper's policy stage may use numpy; this report keeps the first sample's verdict.")
POINTS = {"25 % (update 60)": 60, "50 % (update 120)": 120, "100 % (update 240)": 240}


def curves(table: Path, task: str) -> pd.DataFrame:
    """demonstrator x checkpoint: the true return of each checkpoint's first episode."""
    rows = pd.read_parquet(table)
    rows = rows[(rows["task"] == task) & (rows["episode"] == 0)]
    return rows.pivot_table(index="demonstrator", columns="checkpoint", values="true_return", aggfunc="first")


def mean_ci(values: np.ndarray) -> tuple[float, float]:
    """The 95 % t-interval of the mean of ``values`` (n,)."""
    _mean, low, high = t_interval(values)
    return float(low), float(high)


def _point(curve: pd.DataFrame, checkpoint: int | None) -> pd.Series:
    return curve.mean(axis=1) if checkpoint is None else curve[checkpoint]


def task_lines(task: str) -> tuple[list[list[str]], bool]:
    """The report's rows for one task and whether every point passes."""
    numpy_arm, sb3_all = curves(NUMPY_TABLE, task), curves(SB3_TABLE, task)
    seeds = sorted(set(numpy_arm.index) & set(sb3_all.index))
    if len(seeds) < 5 or len(seeds) < len(numpy_arm):
        raise SystemExit(f"error: {task}: the numpy arm's demonstrators {list(numpy_arm.index)} need SB3 rows in "
                         f"{SB3_TABLE} (found {list(sb3_all.index)}); run `python -m genil demos` for them first")
    lines, passed = [], True
    for label, checkpoint in [*POINTS.items(), ("mean over all checkpoints", None)]:
        fast, sb3 = _point(numpy_arm.loc[seeds], checkpoint), _point(sb3_all.loc[seeds], checkpoint)
        low, high = mean_ci(sb3.to_numpy())
        diff_low, diff_high = mean_ci((fast - sb3).to_numpy())
        inside = bool(low <= fast.mean() <= high)
        passed &= inside
        everyone = _point(sb3_all, checkpoint)
        all_low, all_high = mean_ci(everyone.to_numpy())
        lines.append([task, label, f"{fmt(sb3.mean(), 1)} [{fmt(low, 1)}, {fmt(high, 1)}]", fmt(fast.mean(), 1),
                      f"{fmt((fast - sb3).mean(), 1)} [{fmt(diff_low, 1)}, {fmt(diff_high, 1)}]",
                      "inside" if inside else "**outside**",
                      f"{fmt(everyone.mean(), 1)} [{fmt(all_low, 1)}, {fmt(all_high, 1)}] (n={len(everyone)})"])
    return lines, passed


def report() -> tuple[str, dict[str, bool]]:
    """The report's Markdown and, per task, whether parity holds."""
    lines, verdicts = [], {}
    for task in TASKS:
        task_rows, verdicts[task] = task_lines(task)
        lines += task_rows
    n = {task: len(curves(NUMPY_TABLE, task)) for task in TASKS}
    header = ["task", "point of the budget", "sb3: mean [95 % CI]", "numpy: mean", "numpy - sb3, paired [95 % CI]",
              "numpy mean in sb3's CI", "sb3, all its demonstrators: mean [95 % CI]"]
    verdict = " and ".join(f"{t}: {'parity' if ok else 'NO parity'}" for t, ok in verdicts.items())
    text = "\n".join([
        "# PPO backend parity: `numpy` against SB3",
        "",
        "Regenerated by `python benchmarks/ppo_parity.py` from `results/confirmatory/small/demonstrators.parquet` (sb3) and "
        "`benchmarks/ppo_parity/small/demonstrators.parquet` (numpy); do not edit by hand. True return of one "
        "stochastic-policy episode per checkpoint of the `small` MuJoCo demonstrator config (SB3's PPO defaults, "
        "4 envs × 512 steps per update, `VecNormalize`, 491,520 steps), the same demonstrator seeds in both arms "
        f"({', '.join(f'{t}: {n[t]}' for t in TASKS)} demonstrators). Criterion (fixed before the numpy arm ran): "
        "at every point, numpy's mean lies inside the 95 % t-interval of SB3's mean over the same seeds.",
        "",
        f"**Verdict: {verdict}.** A task without parity keeps SB3's update in its policy stage "
        "(`genil/configuration/presets.py`). " + FOLLOW_UP,
        "",
        markdown_table(header, lines, "llrrrlr"),
        "",
    ])
    return text, verdicts


def main() -> int:
    text, verdicts = report()
    write_text(REPORT, text)
    print(text)
    return 0 if all(verdicts.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
