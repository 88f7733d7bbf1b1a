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
