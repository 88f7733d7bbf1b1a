"""Device selection (``--device auto|cpu|cuda``) and the hardware and code version every run and row records, on the CPU."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pandas as pd
import pytest
import torch
from test_faults import _one_error_line

from genil.cli import main
from genil.core.tasks import get_task
from genil.demos.importers import imported_dir
from genil.infra import devices
from genil.infra.devices import DEVICE_VARIABLE, resolve_device, select_device, selected_device
from genil.infra.provenance import (
    HARDWARE_COLUMNS,
    UNRECORDED,
    code_version,
    cpu_model,
    hardware,
    mixed_hardware,
    torch_build,
)
from genil.infra.results import RUN_COLUMNS, RUN_KEY, load_runs, read_table, table_path, upsert
from genil.methods.registry import preset
from genil.runs.run_spec import RunSpec, resolve_run
from genil.runs.runner import execute
from genil.views.comparison import write_comparison
from genil.views.leaderboard import write_leaderboard

ROOT = Path(__file__).resolve().parent.parent
FIXTURE = ROOT / "tests" / "data" / "halfcheetah_smoke_demos.npz"


@pytest.fixture
def no_gpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setenv(DEVICE_VARIABLE, "cpu")  # restored after the test, whatever main() sets


def test_auto_is_cuda_where_torch_sees_a_gpu_and_cpu_elsewhere(monkeypatch, no_gpu):
    assert resolve_device("auto") == "cpu" and resolve_device("cpu") == "cpu"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == "cuda" and resolve_device("cuda") == "cuda"
    assert resolve_device("cpu") == "cpu", "cpu stays cpu beside a GPU"
    monkeypatch.delenv(DEVICE_VARIABLE)
    assert selected_device() == "cuda", "unset means auto"


def test_select_device_sets_the_variable_workers_inherit(no_gpu):
    assert select_device("auto") == "cpu"
    assert devices.device_setting() == "auto"
    assert select_device(None) == "cpu" and devices.device_setting() == "auto", "None keeps the setting"


def test_cuda_without_a_gpu_is_one_error_line_before_any_work(no_gpu, capsys, tmp_path):
    code = main(["run", "--task", "halfcheetah", "--method", "genil", "--device", "cuda", "--results-dir",
                 str(tmp_path / "results"), "--cache-dir", str(tmp_path / "cache"), "--quiet"])
    assert code == 2
    err = _one_error_line(capsys)
    assert "sees no CUDA GPU" in err and "--device cpu" in err
    assert not (tmp_path / "cache").exists() and not (tmp_path / "results").exists(), "nothing ran"


@pytest.mark.parametrize("argv, setting, wrong", [
    (["--device", "gpu"], "cpu", "unknown device 'gpu'"),
    ([], "tpu", "$GENIL_DEVICE: unknown device 'tpu'"),
])
def test_an_unknown_device_is_one_error_line(monkeypatch, no_gpu, capsys, tmp_path, argv, setting, wrong):
    monkeypatch.setenv(DEVICE_VARIABLE, setting)
    code = main(["run", "--task", "halfcheetah", "--method", "genil", *argv, "--cache-dir", str(tmp_path), "--quiet"])
    assert code == 2 and wrong in _one_error_line(capsys)


def test_hardware_names_the_cpu_the_torch_build_and_the_device():
    stamp = hardware("cpu")
    assert set(stamp) == set(HARDWARE_COLUMNS) and stamp["device"] == "cpu"
    assert stamp["cpu_model"] == cpu_model() and stamp["cpu_model"] not in ("", UNRECORDED)
    assert stamp["torch_build"] == torch_build() and torch_build().startswith(torch.__version__.split("+")[0])


def test_the_code_version_is_dirty_for_changed_code_only_not_for_rows_written_into_tracked_tables(tmp_path):
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@t", *args],
                              capture_output=True, text=True, check=True).stdout.strip()

    for path, text in {"genil/method.py": "x = 1\n", "results/small/runs.csv": "value\n1\n", "README.md": "a\n"}.items():
        (tmp_path / path).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / path).write_text(text)
    git("init", "-q")
    git("add", ".")
    git("commit", "-qm", "first")
    commit = git("rev-parse", "--short=10", "HEAD")
    assert code_version(tmp_path) == commit
    (tmp_path / "results/small/runs.csv").write_text("value\n1\n2\n")
    (tmp_path / "README.md").write_text("b\n")
    assert code_version(tmp_path) == commit, "rows and docs are not code"
    (tmp_path / "genil/method.py").write_text("x = 2\n")
    assert code_version(tmp_path) == commit + "+dirty"


def _imported_fixture(cache: Path) -> None:
    """The committed HalfCheetah demo set, stored as the imported set ``fixture`` (no demonstrator to train)."""
    (imported_dir(cache, "halfcheetah", "fixture")).mkdir(parents=True)
    shutil.copy(FIXTURE, imported_dir(cache, "halfcheetah", "fixture") / "demos.npz")


def test_the_device_is_recorded_beside_the_run_and_on_its_rows_but_not_in_its_key(monkeypatch, no_gpu, tmp_path):
    cache, results = tmp_path / "cache", tmp_path / "results"
    _imported_fixture(cache)
    spec = RunSpec("halfcheetah", "random_reward", 0, "smoke", variant="demos=fixture", demos="fixture")
    monkeypatch.setenv(DEVICE_VARIABLE, "auto")
    result = execute(spec, "extrapolation", results_dir=results, cache_dir=cache, quiet=True)
    stored = json.loads((result.directory / "config.json").read_text())
    assert stored["device"] == {"setting": "auto", "used": "cpu"} and stored["hardware"] == hardware("cpu")
    assert "device" not in stored["config"], "an execution setting, not part of the experiment's config"
    environment = json.loads((result.directory / "environment.json").read_text())
    assert environment["hardware"] == hardware("cpu")
    rows = load_runs(results, "smoke", variant=None)
    assert not rows.empty and (rows[list(HARDWARE_COLUMNS)] == pd.Series(hardware("cpu"))).all().all()
    # Asking for the GPU (where one is seen) names the same run: same key, same directory.
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    for setting in ("cuda", "cpu", "auto"):
        monkeypatch.setenv(DEVICE_VARIABLE, setting)
        again = resolve_run(spec, cache)
        assert (again.key, again.directory) == (stored["key"], result.directory)


def test_tables_without_the_hardware_columns_read_as_unrecorded(tmp_path):
    committed = load_runs(ROOT / "results", "small", variant=None)
    assert (committed[list(HARDWARE_COLUMNS)] == UNRECORDED).all().all()
    old = pd.DataFrame([{c: 0 for c in RUN_COLUMNS if c not in HARDWARE_COLUMNS}])
    path = table_path(tmp_path, "smoke")
    path.parent.mkdir(parents=True)
    old.to_parquet(path, index=False)
    table = read_table(path)
    assert list(table.columns) == list(RUN_COLUMNS) and (table[list(HARDWARE_COLUMNS)] == UNRECORDED).all().all()


def _rows(cpus: list[str], method: str) -> list[dict]:
    """Seeds 0.. of ``method`` on halfcheetah, seed s computed on CPU ``cpus[s]``; both demos fixed at 0 and 1."""
    base = {"preset": "small", "task": "halfcheetah", "variant": "default", "demonstrator": 0, "trial": 0,
            "stage": "policy", "metric": "normalized_score", "code_version": "synthetic", "torch_build": "2.5.1+cpu",
            "device": "cpu"}
    return [{**base, "method": method, "seed": s, "config_hash": f"{method}{s}", "cpu_model": cpu, "value": 0.1 * s}
            for s, cpu in enumerate(cpus)]


def test_compare_and_the_leaderboard_warn_when_a_cell_mixes_hardware(tmp_path):
    mixed = ["AMD EPYC 7B13", "Intel(R) Xeon(R) Platinum 8488C", "AMD EPYC 7B13"]
    rows = pd.DataFrame(_rows(mixed, "genil") + _rows(["AMD EPYC 7B13"] * 3, "trex"), columns=list(RUN_COLUMNS))
    upsert(table_path(tmp_path, "small"), rows, RUN_KEY, RUN_COLUMNS)
    warnings = mixed_hardware(rows)
    assert len(warnings) == 1 and warnings[0].startswith("warning: halfcheetah/genil mixes rows from 2 hardware")
    assert "Intel(R) Xeon(R) Platinum 8488C / 2.5.1+cpu / cpu" in warnings[0]
    assert f"- {warnings[0]}" in write_comparison(tmp_path, "small", "genil", "trex").splitlines()
    assert f"- {warnings[0]}" in write_leaderboard(tmp_path, "small").splitlines()
    one = pd.DataFrame(_rows(["AMD EPYC 7B13"] * 3, "genil"))
    assert mixed_hardware(one) == [] and mixed_hardware(one.drop(columns=list(HARDWARE_COLUMNS))) == []
    assert len(mixed_hardware(pd.concat([one, one.drop(columns=["cpu_model"]).assign(seed=5)]))) == 1, \
        "a row of unrecorded hardware beside recorded ones is a mix"


def test_ppo_and_bc_are_built_on_the_selected_device(monkeypatch, no_gpu):
    import numpy as np

    from genil.core import cloning
    from genil.core.data import Trajectory
    from genil.rl import ppo

    asked = []

    def spy() -> str:
        asked.append(True)
        return "cpu"

    monkeypatch.setattr(ppo, "selected_device", spy)
    monkeypatch.setattr(cloning, "selected_device", spy)
    task = get_task("hopper")
    venv = task.make_vec_env(1, 0)
    assert ppo.make_ppo(task, venv, preset("smoke", "hopper").demos.ppo, 0).device.type == "cpu" and asked
    venv.close()
    asked.clear()
    demo = Trajectory(np.zeros((8, 11), np.float32), np.zeros((8, 3), np.float32), np.zeros(8))
    policy = cloning.train_bc(demo, task, cloning.BCConfig(hidden_size=4, epochs=1), np.random.default_rng(0))
    assert asked and all(p.device.type == "cpu" for p in policy.network.parameters()), "handed back on the CPU"
