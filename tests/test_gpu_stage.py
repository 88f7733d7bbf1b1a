"""Atari's policy stage above smoke needs a GPU: on the CPU `--stage all` runs its extrapolation stage and says so."""

from __future__ import annotations

from pathlib import Path

import pytest

from genil.cli import main
from genil.infra.errors import GenilError
from genil.runs.grid import GridOptions, gpu_notice
from genil.runs.run_spec import RunSpec


def _options(stage: str = "all", policy_on_cpu: bool = False) -> GridOptions:
    return GridOptions(stage=stage, results_dir=Path("r"), cache_dir=Path("c"), policy_on_cpu=policy_on_cpu)


@pytest.mark.parametrize(("spec", "device", "policy_on_cpu", "stage"), [
    (RunSpec("breakout", "genil", 0, "small"), "cpu", False, "extrapolation"),
    (RunSpec("breakout", "genil", 0, "small"), "cpu", True, "all"),
    (RunSpec("breakout", "genil", 0, "small"), "cuda", False, "all"),
    (RunSpec("breakout", "genil", 0, "smoke"), "cpu", False, "all"),
    (RunSpec("hopper", "genil", 0, "small"), "cpu", False, "all"),
])
def test_a_cells_stage_drops_the_policy_stage_only_for_atari_above_smoke_on_the_cpu(spec, device, policy_on_cpu, stage):
    assert _options(policy_on_cpu=policy_on_cpu).stage_of(spec, device) == stage


def test_the_notice_is_one_line_naming_the_tasks_and_the_flag():
    specs = [RunSpec(t, "genil", 0, "small") for t in ("hopper", "spaceinvaders", "breakout")]
    notice = gpu_notice(specs, _options(), "cpu")
    assert notice.startswith("breakout, spaceinvaders: the Atari policy stage needs a GPU at preset small")
    assert "--policy-on-cpu" in notice and "\n" not in notice
    assert gpu_notice(specs, _options(), "cuda") is None and gpu_notice(specs, _options("extrapolation"), "cpu") is None
    assert gpu_notice(specs, _options(policy_on_cpu=True), "cpu") is None
    with pytest.raises(GenilError, match="needs a GPU at preset small and none is here; .* or pass --policy-on-cpu"):
        gpu_notice(specs, _options("policy"), "cpu")


def test_an_explicit_atari_policy_stage_on_the_cpu_is_one_error_before_anything_runs(tmp_path, capsys):
    code = main(["run", "--task", "breakout", "--method", "genil", "--preset", "small", "--stage", "policy",
                 "--device", "cpu", "--cache-dir", str(tmp_path / "cache"), "--results-dir", str(tmp_path / "results")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: the Atari policy stage (breakout) needs a GPU") and err.count("\n") == 1
    assert not (tmp_path / "cache").exists() and not (tmp_path / "results").exists()
