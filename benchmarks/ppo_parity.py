"""Does ``ppo.backend=numpy`` learn as SB3's PPO does? The parity report, ``benchmarks/ppo_parity.md``.

The two arms are demonstrators: the ``small`` MuJoCo demonstrator config (SB3's
PPO defaults, 4 envs x 512 steps per update, ``VecNormalize``, 240 updates,
491,520 steps), trained on the true reward with the same demonstrator seeds,
once with ``demos.ppo.backend=sb3`` (the preset) and once with ``numpy``. Both arms' rows are in
``benchmarks/ppo_parity/small/demonstrators.parquet``, told apart by their demos key (the backend is in
it). The SB3 arm is a copy of the confirmatory demonstrators' rows of those seeds, taken when the
comparison was made: a demonstrator retrained on another CPU is another draw, so the arms stay the
pairs that were trained on one machine even when the confirmatory table's rows are replaced. The
numpy arm:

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

That criterion cannot fail for a reason: SB3 retrained on the same seeds on another CPU fails it against the
SB3 arm. So Hopper is decided by the **equivalence check** (:data:`EQUIVALENCE`, fixed before any of its
numpy rows and before its control's rows were read): an equivalence test with a stated margin on 15
demonstrators per arm, and an SB3-against-SB3 control of the same size that must pass it first.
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

CONFIRMATORY_TABLE = ROOT / "results" / "confirmatory" / "small" / "demonstrators.parquet"
SECOND_CONFIRMATORY_TABLE = ROOT / "results" / "confirmatory2" / "small" / "demonstrators.parquet"
PARITY_TABLE = ROOT / "benchmarks" / "ppo_parity" / "small" / "demonstrators.parquet"
REPORT = ROOT / "benchmarks" / "ppo_parity.md"
TASKS = ("halfcheetah", "hopper")
FOLLOW_UP = ("Hopper failed on seeds 5-9 (two of its five numpy demonstrators stalled near a return of 900). "
             "Fixed before any further row: a second sample, numpy on Hopper seeds 10-19 against the SB3 "
             "demonstrators of the same seeds, must pass the same criterion on its own and on all 15 seeds "
             "together before Hopper's policy stage may use numpy. The first sample's pairs were trained on an Intel "
             "Xeon, the second's on an AMD EPYC: each pair on one machine. That criterion passes or fails SB3 against "
             "itself by the draw of seeds, so the equivalence check below replaces the second sample (its numpy "
             "rows are that check's first ten).")
POINTS = {"25 % (update 60)": 60, "50 % (update 120)": 120, "100 % (update 240)": 240}


def arm_keys(task: str, backend: str, demonstrators) -> set[str]:
    """The demos keys of ``task``'s ``small`` demonstrators ``demonstrators`` trained with PPO ``backend``."""
    from genil.core.tasks import get_task
    from genil.demos.training import demos_key
    from genil.methods.registry import resolve_config

    config = resolve_config("small", task, [f"demos.ppo.backend={backend}"]).demos
    return {demos_key(get_task(task), config, int(d)) for d in demonstrators}


def curves(table: Path, task: str, backend: str | None = None) -> pd.DataFrame:
    """demonstrator x checkpoint: the true return of each checkpoint's first episode (``backend``: that arm only)."""
    rows = pd.read_parquet(table)
    rows = rows[(rows["task"] == task) & (rows["episode"] == 0)]
    if backend is not None:
        rows = rows[rows["demos_key"].isin(arm_keys(task, backend, rows["demonstrator"].unique()))]
    return rows.pivot_table(index="demonstrator", columns="checkpoint", values="true_return", aggfunc="first")


def mean_ci(values: np.ndarray) -> tuple[float, float]:
    """The 95 % t-interval of the mean of ``values`` (n,)."""
    _mean, low, high = t_interval(values)
    return float(low), float(high)


def _point(curve: pd.DataFrame, checkpoint: int | None) -> pd.Series:
    return curve.mean(axis=1) if checkpoint is None else curve[checkpoint]


FIRST_SAMPLE = tuple(range(5, 10))
SECOND_SAMPLE = {"hopper": tuple(range(10, 20))}
"""The follow-up's seeds, per task that failed the first sample."""


def sample_lines(task: str, sample: str, seeds: list[int], numpy_arm: pd.DataFrame, sb3_arm: pd.DataFrame,
                 sb3_all: pd.DataFrame) -> tuple[list[list[str]], bool]:
    """The report's rows for one task on demonstrator ``seeds`` and whether every point passes."""
    lines, passed = [], True
    for label, checkpoint in [*POINTS.items(), ("mean over all checkpoints", None)]:
        fast, sb3 = _point(numpy_arm.loc[seeds], checkpoint), _point(sb3_arm.loc[seeds], checkpoint)
        low, high = mean_ci(sb3.to_numpy())
        diff_low, diff_high = mean_ci((fast - sb3).to_numpy())
        inside = bool(low <= fast.mean() <= high)
        passed &= inside
        everyone = _point(sb3_all, checkpoint)
        all_low, all_high = mean_ci(everyone.to_numpy())
        lines.append([task, sample, label, f"{fmt(sb3.mean(), 1)} [{fmt(low, 1)}, {fmt(high, 1)}]", fmt(fast.mean(), 1),
                      f"{fmt((fast - sb3).mean(), 1)} [{fmt(diff_low, 1)}, {fmt(diff_high, 1)}]",
                      "inside" if inside else "**outside**",
                      f"{fmt(everyone.mean(), 1)} [{fmt(all_low, 1)}, {fmt(all_high, 1)}] (n={len(everyone)})"])
    return lines, passed


def task_lines(task: str) -> tuple[list[list[str]], bool, str]:
    """The report's rows for one task, whether parity holds, and how it was decided."""
    numpy_arm, sb3_arm = curves(PARITY_TABLE, task, "numpy"), curves(PARITY_TABLE, task, "sb3")
    sb3_all = curves(CONFIRMATORY_TABLE, task)
    paired = sorted(set(numpy_arm.index) & set(sb3_arm.index))
    if set(paired) != set(numpy_arm.index) or not set(FIRST_SAMPLE) <= set(paired):
        raise SystemExit(f"error: {task}: the numpy arm's demonstrators {list(numpy_arm.index)} need SB3 rows in "
                         f"{PARITY_TABLE} (found {list(sb3_arm.index)}); copy those of the same machine's "
                         "confirmatory demonstrators there first")
    seeds = [d for d in paired if d in FIRST_SAMPLE]
    lines, first = sample_lines(task, f"first ({seeds[0]}-{seeds[-1]})", seeds, numpy_arm, sb3_arm, sb3_all)
    if first or task not in SECOND_SAMPLE:
        return lines, first, "first sample"
    second = [d for d in paired if d in SECOND_SAMPLE[task]]
    if second != list(SECOND_SAMPLE[task]):
        return lines, False, "first sample failed; second sample not run"
    more, alone = sample_lines(task, f"second ({second[0]}-{second[-1]})", second, numpy_arm, sb3_arm, sb3_all)
    together = [*seeds, *second]
    pooled, both = sample_lines(task, f"both ({together[0]}-{together[-1]})", together, numpy_arm, sb3_arm, sb3_all)
    verdict = (f"first sample failed; second sample {'passed' if alone else 'failed'}, both samples together "
               f"{'passed' if both else 'failed'}")
    return lines + more + pooled, alone and both, verdict


EQUIVALENCE = {
    "task": "hopper",
    "numpy": tuple(range(10, 25)),    # numpy demonstrators, trained on an AMD EPYC (Zen 3) into PARITY_TABLE
    "sb3": tuple(range(10, 25)),      # the first confirmatory run's SB3 demonstrators (AMD EPYC)
    "control": tuple(range(25, 40)),  # the second confirmatory run's SB3 demonstrators (AMD EPYC)
    "margin": 0.30,                   # of the SB3 arm's mean
    "alpha": 0.05,
}
"""The equivalence check. The statistic is each demonstrator's mean true return over its 25 checkpoints (its
learning curve's area); arms are compared unpaired (Welch), since one seed trained by two backends gives two
unrelated runs. Two one-sided Welch t-tests: equivalent when the difference of the means lies within
±margin × the SB3 arm's mean at ``alpha``. The control (SB3 on other seeds against the SB3 arm) must pass first,
or the check has no power and decides nothing. The margin is what 15 demonstrators per arm can show: at the
SB3 arm's spread (sd ~420 around ~1,380) a true difference of 0 passes with ~80 % probability at 30 %."""


def welch_tost(a: np.ndarray, b: np.ndarray, margin: float) -> dict[str, float]:
    """Equivalence of mean(a) and mean(b), shapes (n_a,) and (n_b,), within ±``margin``: two one-sided Welch
    t-tests. Returns ``diff`` (mean(a) - mean(b)), its 90 % interval ``low``/``high``, Welch's ``df`` and ``p``
    (the larger one-sided p; below alpha: equivalent)."""
    from scipy import stats

    var_a, var_b = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    se = float(np.sqrt(var_a + var_b))
    df = float((var_a + var_b) ** 2 / (var_a**2 / (a.size - 1) + var_b**2 / (b.size - 1)))
    diff = float(a.mean() - b.mean())
    p = max(stats.t.sf((diff + margin) / se, df), stats.t.cdf((diff - margin) / se, df))
    half = float(stats.t.ppf(0.95, df)) * se
    return {"diff": diff, "low": diff - half, "high": diff + half, "df": df, "p": float(p)}


def equivalence_lines() -> tuple[list[str], bool | None]:
    """The equivalence check's report lines and verdict: True (numpy equivalent), False (not shown), None (not
    decided: its rows are incomplete, or the control fails)."""
    check, task = EQUIVALENCE, EQUIVALENCE["task"]
    numpy_arm = curves(PARITY_TABLE, task, "numpy").reindex(check["numpy"]).mean(axis=1).dropna()
    sb3_arm = curves(CONFIRMATORY_TABLE, task).reindex(check["sb3"]).mean(axis=1).dropna()
    control = (curves(SECOND_CONFIRMATORY_TABLE, task).reindex(check["control"]).mean(axis=1).dropna()
               if SECOND_CONFIRMATORY_TABLE.is_file() else pd.Series(dtype=float))
    seeds = {name: f"{check[name][0]}-{check[name][-1]}" for name in ("numpy", "sb3", "control")}
    lines = [f"## Equivalence check ({task}; fixed before its numpy rows)", "",
             f"numpy demonstrators {seeds['numpy']} and SB3 on other seeds {seeds['control']} (the control), each "
             f"against SB3 demonstrators {seeds['sb3']}: mean true return over all checkpoints per demonstrator, two "
             f"one-sided Welch t-tests within ±{check['margin']:.0%} of the SB3 arm's mean at alpha "
             f"{check['alpha']:g}. The control must pass, or nothing is decided.", ""]
    have = {"numpy": len(numpy_arm), "sb3": len(sb3_arm), "control": len(control)}
    complete = {name: have[name] == len(check[name]) for name in have}
    if not all(complete.values()):
        lines += ["**Not run yet**: " + ", ".join(f"{name} {have[name]} of {len(check[name])} demonstrators"
                                                  for name in have) + ". Commands: `python -m genil demos --task "
                  "hopper --preset small --demo-seeds $(seq 10 24) --set demos.ppo.backend=numpy --results-dir "
                  "benchmarks/ppo_parity` (the control is the second confirmatory run's own demonstrators).", ""]
    rows, passed = [], {}
    for name, key, arm in (("control (sb3)", "control", control), ("numpy", "numpy", numpy_arm)):
        if not (complete[key] and complete["sb3"]):  # an arm is tested only once all its demonstrators exist
            continue
        margin = check["margin"] * float(sb3_arm.mean())
        result = welch_tost(arm.to_numpy(), sb3_arm.to_numpy(), margin)
        passed[name] = result["p"] < check["alpha"]
        rows.append([name, f"{fmt(arm.mean(), 1)} (n={len(arm)})", f"{fmt(sb3_arm.mean(), 1)} (n={len(sb3_arm)})",
                     f"{fmt(result['diff'], 1)} [{fmt(result['low'], 1)}, {fmt(result['high'], 1)}]",
                     f"±{fmt(margin, 1)}", f"{result['p']:.3g}", "equivalent" if passed[name] else "not shown"])
    if rows:
        lines += [markdown_table(["arm", "mean", "sb3 arm mean", "diff [90 % CI]", "margin", "TOST p", "result"],
                                 rows, "lrrrrrl"), ""]
    control_passes = passed.get("control (sb3)")
    verdict = passed.get("numpy") if control_passes else None
    if control_passes is False:
        lines += ["**Not decided**: the control does not pass, so this check cannot tell a backend from seeds.", ""]
    elif verdict is None and rows:
        lines += ["**Not decided yet**: the control passes; the numpy arm is not complete.", ""]
    elif verdict is not None:
        lines += [{True: "**numpy is equivalent to SB3 on Hopper**: Hopper's policy stage may use it.",
                   False: "**Equivalence not shown**: Hopper keeps SB3's update."}[verdict], ""]
    return lines, verdict


def report() -> tuple[str, dict[str, bool]]:
    """The report's Markdown and, per task, whether parity holds."""
    lines, verdicts, how = [], {}, {}
    for task in TASKS:
        task_rows, verdicts[task], how[task] = task_lines(task)
        lines += task_rows
    equivalence, decided = equivalence_lines()
    if decided is not None:  # the equivalence check decides its task when it decides at all
        verdicts[EQUIVALENCE["task"]], how[EQUIVALENCE["task"]] = decided, "equivalence check"
    header = ["task", "sample (demonstrator seeds)", "point of the budget", "sb3: mean [95 % CI]", "numpy: mean",
              "numpy - sb3, paired [95 % CI]", "numpy mean in sb3's CI", "sb3, all its demonstrators: mean [95 % CI]"]
    verdict = " and ".join(f"{t}: {'parity' if ok else 'NO parity'} ({how[t]})" for t, ok in verdicts.items())
    text = "\n".join([
        "# PPO backend parity: `numpy` against SB3",
        "",
        "Regenerated by `python benchmarks/ppo_parity.py` from `benchmarks/ppo_parity/small/demonstrators.parquet` "
        "(both arms, each pair trained on one machine) and `results/confirmatory/small/demonstrators.parquet` "
        "(the last column); do not edit by hand. True return of one "
        "stochastic-policy episode per checkpoint of the `small` MuJoCo demonstrator config (SB3's PPO defaults, "
        "4 envs × 512 steps per update, `VecNormalize`, 491,520 steps), the same demonstrator seeds in both arms. "
        "Criterion (fixed before the numpy arm ran): at every point, numpy's mean lies inside the 95 % t-interval "
        "of SB3's mean over the same seeds.",
        "",
        f"**Verdict: {verdict}.** A task without parity keeps SB3's update in its policy stage "
        "(`genil/configuration/presets.py`). " + FOLLOW_UP,
        "",
        markdown_table(header, lines, "lllrrrlr"),
        "",
        *equivalence,
    ])
    return text, verdicts


def main() -> int:
    text, verdicts = report()
    write_text(REPORT, text)
    print(text)
    return 0 if all(verdicts.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
