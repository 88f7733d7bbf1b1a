"""Faults an outside probe found, each now refused in one line or handled correctly, nothing stored lost.

* Stage files read back with impossible values (a Spearman of 5.0, text for a number, a list for the fit's
  report) are recomputed, never copied into the tables.
* A full disk under the results or the cache is one ``error:`` line naming the file; the table stays intact and
  no partial run file is left (a monkeypatched ENOSPC for the table; a real file-size limit, RLIMIT_FSIZE, for
  torch's writer in a subprocess).
* A symlinked table is written through; a view (``ablations.sweep summary``) creates nothing.
* SIGTERM to a ``grid --jobs 2`` parent stops its workers; a SIGINTed journal sweep trial's parameters are
  queued again; an error after a MuJoCo env was built stays one line.

The lost database connection and the embedded server of a killed test run are in ``tests/test_postgres.py``.
Every run uses the committed demo fixture (``tests/data``) pre-seeded in a fresh cache.
"""

from __future__ import annotations

import errno
import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import optuna
import pandas as pd
import pytest
from optuna.storages.journal import JournalFileBackend
from optuna.trial import TrialState
from test_imports import write_folder
from test_reliability import (
    TASK,
    TEMPORARY,
    Workspace,
    _env,
    file_contains,
    workspace,
)
from test_sweep import _fake_context, _fake_score

from ablations import sweep
from genil.cli import main
from genil.core.data import DemoSet
from genil.infra.progress import make_log
from genil.infra.results import read_table, table_path
from genil.runs.run_spec import RunSpec, resolve_run
from genil.runs.runner import execute

ROOT = Path(__file__).resolve().parent.parent
TREX = ["run", "--task", TASK, "--method", "trex", "--seed", "0", "--preset", "smoke"]


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Workspace:
    """A workspace holding a finished T-REX extrapolation run on the fixture."""
    space = workspace(tmp_path_factory.mktemp("finished"))
    assert main(space.argv(*TREX)) == 0
    return space


def _copy(space: Workspace, to: Path) -> tuple[Workspace, Path]:
    """A copy of ``space`` and its T-REX run directory."""
    shutil.copytree(space.root, to)
    copy = Workspace(to)
    return copy, resolve_run(RunSpec(TASK, "trex", 0, "smoke"), copy.cache).directory


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    return err.removeprefix("error: ").strip()


def _temporary_files(*roots: Path) -> list[Path]:
    return [p for root in roots for p in Path(root).rglob("*") if TEMPORARY.match(p.name)]


def _edit_json(path: Path, edit) -> None:
    data = json.loads(path.read_text())
    path.write_text(json.dumps(edit(data)))


def _metric(name, value):
    return lambda data: {**data, "metrics": {**data["metrics"], name: value}}


def _point(field, value):
    return lambda data: {**data, "points": [{**data["points"][0], field: value}, *data["points"][1:]]}


@pytest.mark.parametrize(("name", "edit", "fault"), [
    ("extrapolation.json", _metric("spearman", 5.0), "metric spearman is 5.0, outside [-1, 1]"),
    ("extrapolation.json", _metric("kendall", "abc"), "metric kendall is 'abc', not a number"),
    ("extrapolation.json", _point("true_return", "abc"), "point 0's true_return is 'abc'"),
    ("fit.json", lambda data: [], "it must be an object"),
    ("extrapolation.json", lambda data: {**data, "hardware": "a GPU"},
     "hardware is 'a GPU', not one string for each of ['cpu_model', 'torch_build', 'device']"),
], ids=["spearman 5.0", "text metric", "text point", "fit.json a list", "hardware a string"])
def test_a_corrupt_stage_file_is_recomputed_never_copied_into_the_table(finished, tmp_path, capsys, name, edit, fault):
    space, directory = _copy(finished, tmp_path / "copy")
    _edit_json(directory / name, edit)
    assert main(space.argv(*TREX)) == 0, capsys.readouterr().err
    pd.testing.assert_frame_equal(space.runs(), finished.runs())  # the values of the uncorrupted run
    pd.testing.assert_frame_equal(space.points(), finished.points())
    assert f"{directory / name} is corrupt ({fault}); running that stage again" in (directory / "log.txt").read_text()
    again, original = (json.loads((root / directory.relative_to(space.root) / name).read_text())
                       for root in (space.root, finished.root))
    if name == "fit.json":  # the fit's report holds its timings
        assert again.keys() == original.keys() and again["n_pairs"] == original["n_pairs"]
    else:
        assert again == original


def test_rows_of_a_cached_stage_name_the_hardware_that_computed_it(finished, tmp_path, capsys):
    space, directory = _copy(finished, tmp_path / "copy")
    elsewhere = {"cpu_model": "Other CPU", "torch_build": "2.13.0+cu128", "device": "cuda (Other GPU)"}
    _edit_json(directory / "extrapolation.json", lambda data: {**data, "hardware": elsewhere})
    assert main(space.argv(*TREX)) == 0, capsys.readouterr().err
    made_on = space.runs()[list(elsewhere)].drop_duplicates()
    assert made_on.to_dict("records") == [elsewhere], "a cached stage keeps the hardware it was computed on"
    _edit_json(directory / "extrapolation.json", lambda data: {k: v for k, v in data.items() if k != "hardware"})
    assert main(space.argv(*TREX)) == 0, capsys.readouterr().err
    assert set(space.runs()["cpu_model"]) == {"unrecorded"}, "a stage file older than the record: unrecorded"
    assert set(finished.runs()["cpu_model"]) not in ({"unrecorded"}, {"Other CPU"})


def test_a_corrupt_policy_record_is_evaluated_again(tmp_path, capsys):
    space = workspace(tmp_path / "bc")
    bc = ["run", "--task", TASK, "--method", "bc", "--preset", "smoke", "--stage", "policy"]
    assert main(space.argv(*bc)) == 0
    first = space.runs()
    directory = resolve_run(RunSpec(TASK, "bc", 0, "smoke"), space.cache).directory
    record = json.loads((directory / "policy_0.json").read_text())
    (directory / "policy_0.json").write_text(json.dumps({"return_mean": "abc"}))
    assert main(space.argv(*bc)) == 0, capsys.readouterr().err
    pd.testing.assert_frame_equal(space.runs(), first)
    assert "policy_0.json is corrupt (it must be an object with \"trial\": 0)" in (directory / "log.txt").read_text()
    assert {k: v for k, v in json.loads((directory / "policy_0.json").read_text()).items() if k != "seconds"} == {
        k: v for k, v in record.items() if k != "seconds"}


def test_a_full_results_disk_is_one_line_and_the_table_stays_intact(finished, tmp_path, capsys, monkeypatch):
    space, _ = _copy(finished, tmp_path / "copy")
    before = space.runs()
    write = pd.DataFrame.to_parquet

    def full(frame, path, *args, **kwargs):
        if space.results in Path(path).parents:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # what pyarrow raises on a full disk
        return write(frame, path, *args, **kwargs)

    monkeypatch.setattr(pd.DataFrame, "to_parquet", full)
    assert main(space.argv(*TREX)) == 2
    message = _one_error_line(capsys)
    assert message.startswith(f"cannot write {table_path(space.results, 'smoke')}: No space left on device; free space")
    monkeypatch.undo()
    pd.testing.assert_frame_equal(space.runs(), before)
    assert _temporary_files(space.root) == []


def _file_size_limit(limit: int):
    def apply() -> None:  # in the child: writes past ``limit`` bytes fail (EFBIG) instead of killing it (SIGXFSZ)
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return apply


def test_a_full_cache_disk_is_one_line_and_leaves_no_partial_run_files(tmp_path):
    """The config, log and such fit under the limit; the learned reward (~0.5 MB at smoke) does not."""
    space = workspace(tmp_path / "full")
    directory = resolve_run(RunSpec(TASK, "trex", 0, "smoke"), space.cache).directory
    done = subprocess.run([sys.executable, "-m", "genil", *space.argv(*TREX)], cwd=ROOT, env=_env(), capture_output=True,
                          text=True, timeout=300, preexec_fn=_file_size_limit(100_000))
    assert done.returncode == 2, done.stderr
    assert done.stderr.count("\n") == 1 and "Traceback" not in done.stderr
    assert done.stderr.startswith(f"error: cannot write {directory / 'reward.pt'}: the file could not be written out")
    assert sorted(p.name for p in directory.iterdir()) == ["command.txt", "config.json", "environment.json", "log.txt"]
    assert _temporary_files(space.root) == [] and not table_path(space.results, "smoke").exists()


def test_a_symlinked_table_is_written_through(finished, tmp_path):
    space, _ = _copy(finished, tmp_path / "copy")
    link, target = table_path(space.results, "smoke"), tmp_path / "elsewhere" / "runs.parquet"
    target.parent.mkdir()
    earlier = finished.runs().assign(seed=7)  # another run's rows, kept in the table the link points to
    earlier.to_parquet(target, index=False)
    link.unlink()
    link.symlink_to(target)
    execute(RunSpec(TASK, "trex", 0, "smoke"), "extrapolation", results_dir=space.results, cache_dir=space.cache,
            quiet=True)
    assert link.is_symlink() and link.resolve() == target
    table = read_table(target)
    assert len(table) == 2 * len(finished.runs()) and set(table["seed"]) == {0, 7}


@pytest.mark.parametrize("storage", [None, "journal"])
def test_sweep_summary_of_nothing_is_one_line_and_creates_nothing(tmp_path, capsys, storage):
    extra = [] if storage is None else ["--storage", f"journal:{tmp_path / 'results' / 'study.log'}"]
    argv = ["summary", "--task", TASK, "--results-dir", str(tmp_path / "results"), "--cache-dir", str(tmp_path / "c")]
    assert sweep.main([*argv, *extra, "--quiet"]) == 2
    assert _one_error_line(capsys).startswith("no sweep storage at ")
    assert list(tmp_path.iterdir()) == []


def _session(sid: int) -> list[int]:
    """The pids of the live processes in session ``sid`` (a process started with start_new_session and its children)."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":
            pids.append(int(stat.parent.name))
    return pids


def _files(root: Path) -> dict[str, int]:
    return {str(p): p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}


@pytest.mark.slow  # ~12 s; test_reliability's SIGKILL-to-the-grid test covers a stopped grid by default
def test_sigterm_to_a_grid_parent_stops_its_workers(tmp_path):
    space = workspace(tmp_path / "grid")
    argv = space.argv("grid", "--tasks", TASK, "--methods", "genil", "trex", "--seeds", "0", "1", "--demo-seeds", "0",
                      "--preset", "smoke", "--stage", "extrapolation", "--jobs", "2", "--set", "reward.epochs=60")
    log_dir = tmp_path / "proc"
    log_dir.mkdir()
    parent = subprocess.Popen([sys.executable, "-m", "genil", *argv], cwd=ROOT, env=_env(), start_new_session=True,
                              stdout=open(log_dir / "stdout", "w"), stderr=open(log_dir / "stderr", "w"))
    try:
        deadline = time.monotonic() + 120
        logs = lambda: list((space.cache / "runs").rglob("log.txt"))  # noqa: E731
        while not (len(logs()) >= 2 and all(file_contains(p, r"epoch 1/60\b")() for p in logs())):
            assert parent.poll() is None and time.monotonic() < deadline, (log_dir / "stderr").read_text()
            time.sleep(0.05)
        assert len(_session(parent.pid)) >= 3, "the parent, the forkserver and two workers"
        parent.send_signal(signal.SIGTERM)
        assert parent.wait(timeout=60) == 130
        deadline = time.monotonic() + 30
        while _session(parent.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _session(parent.pid) == [], "a worker outlived its parent"
        written = _files(space.root)
        time.sleep(1.0)
        assert _files(space.root) == written, "nothing writes after the stop"
        assert not table_path(space.results, "smoke").exists(), "no cell finished"
        assert (log_dir / "stderr").read_text().strip().endswith("the run resumes where it stopped")
    finally:
        for pid in _session(parent.pid):  # only if the test failed: nothing of this grid may outlive it
            os.kill(pid, signal.SIGKILL)
        parent.wait()


@pytest.fixture
def sigint_interrupts():
    """SIGINT raises KeyboardInterrupt in this test, as in a terminal, even where the suite was started in the
    background (a shell starts background jobs with SIGINT ignored, and Python keeps an inherited SIG_IGN)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def test_an_interrupted_journal_trial_is_queued_again(tmp_path, sigint_interrupts):
    """SIGINT during a trial (as to a worker on a journal storage): its parameters run again, as after SIGTERM."""
    storage = optuna.storages.JournalStorage(JournalFileBackend(str(tmp_path / "study.log")))
    calls = []

    def interrupted(spec):
        calls.append(spec)
        if len(calls) == 5:  # trial 1, seed 1 (three seeds a trial)
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1)
        return _fake_score(spec)

    ctx = _fake_context(interrupted)
    study = sweep.open_sweep_study(storage, "interrupted", ctx, "none")
    with pytest.raises(KeyboardInterrupt):
        sweep.run_worker(study, ctx, 4, make_log(quiet=True), heartbeat=5.0)
    trials = study.get_trials(deepcopy=False)
    assert [t.state for t in trials] == [TrialState.COMPLETE, TrialState.FAIL, TrialState.WAITING]
    assert trials[2].params == trials[1].params

    ctx = _fake_context(_fake_score)
    study = sweep.open_sweep_study(storage, "interrupted", ctx, "none")
    sweep.run_worker(study, ctx, 4, make_log(quiet=True), heartbeat=5.0)
    trials = study.get_trials(deepcopy=False)
    assert [t.state for t in trials].count(TrialState.COMPLETE) == 4
    assert trials[2].state == TrialState.COMPLETE and trials[2].params == trials[1].params
    notes = sweep.trial_rows(study, ctx).set_index("trial")["note"]
    assert notes[1] == "KeyboardInterrupt: ; interrupted; run again as trial 2"
    assert notes[2] == "re-run of interrupted trial 1"


def test_an_error_after_a_mujoco_env_was_built_is_one_line(tmp_path, capfd):
    """Import builds the task's env to check action shapes; MuJoCo's deprecation warning no longer precedes the error."""
    demo_set = DemoSet.load(Path(__file__).parent / "data" / "halfcheetah_smoke_demos.npz")
    folder = write_folder(tmp_path / "episodes", demo_set, 3)
    name = json.loads((folder / "manifest.json").read_text())["episodes"][0]["file"]
    with np.load(folder / name) as archive:
        arrays = dict(archive)
    np.savez(folder / name, **{**arrays, "actions": arrays["actions"][:, :2]})
    code = main(["demos", "import", "--task", TASK, "--from", str(folder), "--name", "x", "--cache-dir", str(tmp_path)])
    err = capfd.readouterr().err
    assert code == 2 and err.count("\n") == 1 and err.startswith(f"error: {name} has actions of shape (2,)"), err


def test_a_full_disk_while_a_report_is_written_leaves_its_markdown_and_csv_as_they_were(tmp_path, monkeypatch):
    """A report's two files move into place together: the second one failing to write leaves the first untouched."""
    from genil.infra.errors import GenilError
    from genil.infra.store import write_texts

    report, numbers = tmp_path / "analysis_x.md", tmp_path / "analysis_x.csv"
    report.write_text("old report\n")
    numbers.write_text("old,numbers\n")
    write = Path.write_text

    def full(path, text, *args, **kwargs):
        if path.suffix == ".csv":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return write(path, text, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", full)
    with pytest.raises(GenilError, match="cannot write .*analysis_x.csv: No space left on device"):
        write_texts({report: "new report\n", numbers: "new,numbers\n"})
    monkeypatch.undo()
    assert (report.read_text(), numbers.read_text()) == ("old report\n", "old,numbers\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["analysis_x.csv", "analysis_x.md"]
