"""``python -m ablations.policy_settings`` at smoke size: every setting runs, the summary is the table's unit means."""

from __future__ import annotations

import json

import torch

from ablations import policy_settings
from genil.core.reward.model import RewardModel
from genil.infra.results import load_runs
from genil.views.reports import unit_means


def test_settings_run_and_the_summary_is_the_tables_unit_means(halfcheetah_demos, cache_dir, tmp_path, capsys):
    argv = ["--tasks", "halfcheetah", "--methods", "genil", "oracle", "--seeds", "0", "--preset", "smoke",
            "--results-dir", str(tmp_path), "--cache-dir", str(cache_dir), "--quiet"]
    assert policy_settings.main(argv) == 0
    runs = load_runs(tmp_path, "smoke", variant=None)
    policy = runs[(runs["stage"] == "policy") & (runs["metric"] == "return_mean")]
    ran = set(zip(policy["method"], policy["variant"], strict=True))
    labels = {s: policy_settings.label(s) for s in policy_settings.SETTINGS}
    assert ran == {("genil", labels["no-obs-norm"]), ("genil", labels["obs-norm"]), ("genil", labels["step-std-clip"]),
                   ("oracle", labels["no-obs-norm"]), ("oracle", labels["obs-norm"])}, "the oracle learns no reward to scale"
    text = (tmp_path / "summary.md").read_text()
    assert text.strip() in capsys.readouterr().out
    for (method, variant), rows in policy.groupby(["method", "variant"]):
        setting = next(s for s, v in labels.items() if v == variant)
        mean = unit_means(rows)["value"].mean()
        assert f"| halfcheetah | `{method}` | {setting} | 1 | {mean:.3f} ± — |" in text
    # The learned reward does not depend on the policy setting: every genil setting fitted the same net.
    nets = []
    for config in cache_dir.glob("runs/smoke/halfcheetah/genil/demo0-seed0-*/config.json"):
        if json.loads(config.read_text())["spec"]["variant"] in {labels[s] for s in labels}:
            nets.append(RewardModel.load(config.parent / "reward.pt").state_dict())
    assert len(nets) == 3
    for net in nets[1:]:
        assert all(torch.equal(net[k], nets[0][k]) for k in nets[0])


TUNING_CANDIDATES = ("fast-307k", "demonstrator-ppo-246k", "demonstrator-ppo-246k-scaled", "demonstrator-ppo-369k-scaled")
CHOSEN = "demonstrator-ppo-246k-scaled"


def test_the_small_hopper_policy_stage_is_the_setting_its_tuning_rows_choose():
    """The rule, fixed before the rows: the cheapest candidate whose oracle IQM normalised score over demonstrators
    0-4 is >= 2.0; between equally cheap ones, the higher IQM (committed rows in results/small/policy_settings)."""
    from pathlib import Path

    from genil.estimators.stats import iqm
    from genil.methods.registry import preset, resolve_config

    # The candidates ran on the numpy backend; Hopper's policy stage keeps SB3's update (benchmarks/ppo_parity.md).
    chosen = [o for o in policy_settings.SETTINGS[CHOSEN] if not o.startswith("policy.ppo.backend=")]
    tuned = resolve_config("small", "hopper", [*chosen, "policy.ppo.backend=sb3"]).policy
    assert preset("small", "hopper").policy == tuned
    root = Path(__file__).resolve().parent.parent / "results" / "small" / "policy_settings"
    runs = load_runs(root, "small", variant=None)
    oracle = runs[(runs["task"] == "hopper") & (runs["method"] == "oracle") & (runs["stage"] == "policy")
                  & (runs["metric"] == "normalized_score")]
    scores, steps = {}, {}
    for setting in TUNING_CANDIDATES:
        units = unit_means(oracle[oracle["variant"] == policy_settings.label(setting)])
        assert sorted(units["demonstrator"]) == [0, 1, 2, 3, 4], setting
        scores[setting] = float(iqm(units["value"]))
        steps[setting] = resolve_config("small", "hopper", policy_settings.SETTINGS[setting]).policy.timesteps
    passing = [s for s in TUNING_CANDIDATES if scores[s] >= 2.0]
    cheapest = [s for s in passing if steps[s] == min(steps[p] for p in passing)]
    assert CHOSEN == max(cheapest, key=scores.get), (scores, steps)
