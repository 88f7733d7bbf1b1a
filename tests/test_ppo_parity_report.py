"""The committed PPO parity report (``benchmarks/ppo_parity.md``) is what its script makes of the committed tables."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _parity_module():
    spec = importlib.util.spec_from_file_location("ppo_parity", ROOT / "benchmarks" / "ppo_parity.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_parity_report_regenerates_and_each_tasks_policy_stage_follows_its_verdict():
    from genil.methods.registry import preset

    parity = _parity_module()
    text, verdicts = parity.report()
    assert text == parity.REPORT.read_text(), "regenerate it: python benchmarks/ppo_parity.py"
    assert set(verdicts) == set(parity.TASKS)
    for task, holds in verdicts.items():
        for name in ("smoke", "small", "paper"):
            assert preset(name, task).policy.ppo.backend == ("numpy" if holds else "sb3"), (name, task)
            assert preset(name, task).demos.ppo.backend == "sb3", "demonstrators keep one trainer"


def test_both_arms_use_the_same_demonstrator_seeds_and_the_numpy_backend_keys_apart():
    parity = _parity_module()
    for task in parity.TASKS:
        numpy_arm, sb3_arm = parity.curves(parity.PARITY_TABLE, task, "numpy"), parity.curves(parity.PARITY_TABLE, task, "sb3")
        assert len(numpy_arm) >= 5 and set(numpy_arm.index) == set(sb3_arm.index), task
        seeds = list(numpy_arm.index)
        assert not parity.arm_keys(task, "numpy", seeds) & parity.arm_keys(task, "sb3", seeds), \
            "backend numpy is in the demonstrator key"


def test_the_equivalence_check_is_statsmodels_welch_tost_and_refuses_to_decide_when_its_control_fails():
    import numpy as np
    from statsmodels.stats.weightstats import ttost_ind

    parity = _parity_module()
    rng = np.random.default_rng(4)
    a, b = rng.normal(1400, 400, 15), rng.normal(1300, 450, 15)
    result = parity.welch_tost(a, b, 400.0)
    assert result["p"] == ttost_ind(a, b, -400.0, 400.0, usevar="unequal")[0]
    assert result["low"] < result["diff"] < result["high"] and result["diff"] == a.mean() - b.mean()
    assert parity.welch_tost(a, b + 2000, 400.0)["p"] > 0.99  # far apart: equivalence not shown
    lines, verdict = parity.equivalence_lines()
    numpy_rows = parity.curves(parity.PARITY_TABLE, "hopper", "numpy").reindex(parity.EQUIVALENCE["numpy"]).dropna()
    if len(numpy_rows) < len(parity.EQUIVALENCE["numpy"]):
        assert verdict is None and any(line.startswith("**Not run yet**") for line in lines)



def test_the_control_is_tested_once_its_arms_are_complete_and_alone_decides_nothing(tmp_path):
    import numpy as np
    import pandas as pd

    parity = _parity_module()
    check = parity.EQUIVALENCE
    second = tmp_path / "demonstrators.parquet"
    second.touch()
    parity.SECOND_CONFIRMATORY_TABLE = second
    spread = 1400.0 + 40.0 * (np.arange(15) % 5)  # per demonstrator: its mean true return over the checkpoints
    arms = {"sb3": pd.Series(spread, index=check["sb3"]), "numpy": pd.Series(dtype=float)}

    def curves(table, task, backend=None):
        if table == second:
            return arms["control"].to_frame("curve")
        return arms["numpy" if backend == "numpy" else "sb3"].to_frame("curve")

    parity.curves = curves
    for control, shown in ((spread[::-1], "equivalent"), (spread + 2000.0, "not shown")):
        arms["control"] = pd.Series(control, index=check["control"])
        lines, verdict = parity.equivalence_lines()
        text = "\n".join(lines)
        assert verdict is None and "**Not run yet**: numpy 0 of 15" in text
        assert f"| control (sb3) | {control.mean():.1f} (n=15) |" in text and text.count("| numpy |") == 0
        assert f"| {shown} |" in text
        assert ("the control passes; the numpy arm is not complete" in text) == (shown == "equivalent")
        assert ("the control does not pass" in text) == (shown == "not shown")
