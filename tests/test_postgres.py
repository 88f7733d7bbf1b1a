"""The many-machine path on a real PostgreSQL server (the session's ``postgres`` fixture, pgserver).

Sweep and grid workers are separate ``python -m`` processes sharing one
study; runs use the committed smoke HalfCheetah demos (``tests/data``) with
few snippet pairs and one reward epoch, so a trial costs a second or two.
Each test has its own database and its own fresh run cache, so no trial
finishes from a cache warmed by another test.
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import optuna
import pandas as pd
import pytest
from optuna.trial import TrialState
from test_sweep import FAST, ROOT, STUDY, _env, _fake_context, _fake_score, _finished, _worker, kill_mid_trial

from ablations import sweep
from genil.cli import main as genil_main
from genil.infra import db
from genil.infra.errors import GenilError
from genil.infra.progress import make_log
from genil.infra.results import RUN_KEY, read_table, table_path
from genil.infra.studies import resolve_storage, storage_connection
from genil.runs.grid import GridOptions, expand, run_grid
from tools import regression_guard as guard


def _fresh_cache(path: Path) -> Path:
    """A run cache holding only the committed smoke HalfCheetah demos (no demonstrator is trained)."""
    guard.seeded_cache("halfcheetah_smoke", path)
    return path


@pytest.fixture
def run_cache(tmp_path) -> Path:
    return _fresh_cache(tmp_path / "cache")


def _study(url: str, name: str = STUDY):
    return optuna.load_study(study_name=name, storage=resolve_storage(url))


def _spawn(processes, command: list[str], log: Path) -> subprocess.Popen:
    """A worker process (killed when the test ends: the ``processes`` fixture); its stderr goes to ``log`` (kept on
    the process as ``.log``)."""
    process = processes(command, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=open(log, "w"), text=True)
    process.log = log  # type: ignore[attr-defined]
    return process


def _wait_all(workers: list[subprocess.Popen], timeout: float = 600) -> list[str]:
    """Every worker's stdout once all have exited 0."""
    outputs = [w.communicate(timeout=timeout)[0] for w in workers]
    assert [w.returncode for w in workers] == [0] * len(workers), [w.log.read_text()[-2000:] for w in workers]
    return outputs


def _sweep_rows_once(results: Path, study) -> None:
    """Every finished trial's reported seeds have their tidy rows, each (seed, metric) exactly once.

    The killed trial's variant may hold more: a seed it finished before the kill is still in the table, while its
    rerun (same parameters, same variant) may be pruned sooner, the pruner having seen more trials by then.
    """
    runs = read_table(table_path(results / "sweeps", "smoke"))
    assert not runs.duplicated(list(RUN_KEY)).any()
    killed = {t.user_attrs.get("variant") for t in study.get_trials(states=(TrialState.FAIL,))}
    for trial in _finished(study):
        if not trial.intermediate_values:
            continue
        seeds = set(trial.user_attrs["seeds"])
        reported = set(trial.user_attrs["seeds"][: len(trial.intermediate_values)])
        rows = runs[runs["variant"] == trial.user_attrs["variant"]]
        if trial.user_attrs["variant"] in killed:
            assert reported <= set(rows["seed"]) <= seeds, trial.number
        else:
            assert set(rows["seed"]) == reported, trial.number
        assert rows.groupby(["seed", "metric"]).size().eq(1).all(), trial.number


@pytest.mark.slow  # ~25 s; the default suite shares a postgres study through the grid workers' test
def test_sweep_workers_on_postgres_share_one_study_and_survive_a_killed_worker(postgres, run_cache, tmp_path, capsys, processes):
    """Three workers, one SIGKILLed mid-trial and started again: exactly the trial limit, nothing lost or doubled."""
    url = postgres.database("sweep_workers")
    results = tmp_path / "results"
    command = _worker(run_cache, results, "--trials", "6", "--seeds", "2", "--heldout-seeds", "0", "--heartbeat", "1",
                      "--storage", url)
    workers = [_spawn(processes, command, tmp_path / f"worker{i}.log") for i in range(3)]
    before, killed = kill_mid_trial(lambda: _study(url), workers)
    survivors = [w for w in workers if w.returncode != -signal.SIGKILL]
    assert len(survivors) == 2
    assert _study(url).trials[killed].state == TrialState.RUNNING, "the trial ended before the kill landed"
    survivors.append(_spawn(processes, command, tmp_path / "restarted.log"))
    _wait_all(survivors)

    study = _study(url)
    finished = _finished(study)
    assert len(finished) == 6, [(t.number, t.state.name) for t in study.trials]
    assert not study.get_trials(states=(TrialState.RUNNING, TrialState.WAITING))
    for number, (value, params) in before.items():  # nothing lost: every trial completed before the kill is unchanged
        assert (study.trials[number].state, study.trials[number].value, study.trials[number].params) == (
            TrialState.COMPLETE, value, params)
    failed = [t for t in study.get_trials(states=(TrialState.FAIL,)) if not t.user_attrs.get("surplus")]
    assert [t.number for t in failed] == [killed]
    assert [t.params for t in finished].count(failed[0].params) == 1, "the killed trial's parameters are run again"
    assert len({tuple(sorted(t.params.items())) for t in finished}) == 6, "two trials drew the same parameters"
    assert len({t.user_attrs["worker"] for t in finished}) >= 2, "the trials were not shared between workers"
    _sweep_rows_once(results, study)
    table = pd.read_parquet(results / "smoke" / "sweep_trials.parquet")
    assert table["state"].isin(["COMPLETE", "PRUNED"]).sum() == 6
    assert table.set_index("trial")["note"][killed].startswith("stale:")
    assert any("marked FAIL, its parameters are run again" in w.log.read_text() for w in survivors)

    # A worker with another setup is refused, naming the difference, and adds nothing to the study.
    seeds = command.index("--seeds")
    assert sweep.main([*command[3:seeds], "--seeds", "3", *command[seeds + 2:], "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "seeds: study has [0, 1], this command has [0, 1, 2]" in err
    assert len(_study(url).trials) == len(study.trials)


# Optuna's heartbeat thread does not retry: a beat that finds the database down ends the thread (the trial then
# goes stale and its parameters are run again), and pytest reports that thread's exception.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_database_restart_between_trials_reconnects_and_a_lost_database_is_a_clear_error(postgres):
    """Restarted while no call is in flight: the worker reconnects (pool_pre_ping) and goes on.
    Down when the worker calls it: the worker stops with one clear error; restarted, it finishes the study.
    The workers beat through Optuna's RDB heartbeat, as ``python -m ablations.sweep`` does on an RDB."""
    url = postgres.database("sweep_restart")
    log = make_log(quiet=True)

    def open_study(name, ctx, heartbeat):
        storage = resolve_storage(url, heartbeat=heartbeat, on_stale=sweep.stale_retry())
        return sweep.open_sweep_study(storage, name, ctx, "none")
    calls = []

    def restarting(spec):
        calls.append(spec)
        if len(calls) == 2:
            postgres.stop()
            postgres.start()
        return _fake_score(spec)

    ctx = _fake_context(restarting)
    study = open_study("restart", ctx, 5.0)
    sweep.run_worker(study, ctx, 3, log, heartbeat=5.0, storage_beats=True)
    assert len(_finished(study)) == 3 and len(study.trials) == 3

    def stopping(spec):
        if spec.seed == 1:
            postgres.stop()
        return _fake_score(spec)

    ctx = _fake_context(stopping)
    study = open_study("down", ctx, 1.0)
    with pytest.raises(GenilError, match=r"lost the connection to the Optuna storage .*Restart this worker"):
        with storage_connection(url):
            sweep.run_worker(study, ctx, 3, log, heartbeat=1.0, storage_beats=True)
    postgres.start()
    ctx = _fake_context(_fake_score)
    study = open_study("down", ctx, 1.0)
    assert [t.state for t in study.trials] == [TrialState.RUNNING], "the interrupted trial is left for the stale check"
    sweep.run_worker(study, ctx, 3, log, heartbeat=1.0, storage_beats=True, poll=0.1)
    assert len(_finished(study)) == 3
    assert study.trials[0].state == TrialState.FAIL
    assert sweep.trial_rows(study, ctx).set_index("trial")["note"][0].startswith("stale:")


GRID = ["--tasks", "halfcheetah", "--methods", "genil", "trex", "--seeds", "0", "1", "--preset", "smoke",
        "--stage", "extrapolation", *FAST]


def test_two_grid_workers_on_postgres_run_every_cell_once(postgres, run_cache, tmp_path, capsys, processes):
    url = postgres.database("grid_two")
    results = tmp_path / "results"
    specs = expand(["halfcheetah"], ["genil", "trex"], [0, 1], "smoke", FAST[1::2], ",".join(sorted(FAST[1::2])))
    run_grid(specs, GridOptions(stage="extrapolation", results_dir=tmp_path / "reference",
                                cache_dir=_fresh_cache(tmp_path / "reference-cache"), quiet=True))

    command = [sys.executable, "-m", "genil", "grid", *GRID, "--storage", url, "--study-name", "grid",
               "--cache-dir", str(run_cache), "--results-dir", str(results), "--heartbeat", "2", "--quiet"]
    outputs = _wait_all([_spawn(processes, command, tmp_path / f"grid{i}.log") for i in range(2)])
    ran = [int(out.split("this worker ran ")[1].split()[0]) for out in outputs]
    assert sum(ran) == len(specs), outputs

    study = _study(url, "grid")
    complete = sorted(t.user_attrs["cell"] for t in study.get_trials(states=(TrialState.COMPLETE,)))
    assert complete == sorted(spec.label() for spec in specs), "every cell exactly once"
    logs = sorted(run_cache.glob("runs/smoke/halfcheetah/*/*/log.txt"))
    assert len(logs) == len(specs), logs
    for log in logs:  # each cell executed by one worker only
        assert log.read_text().count(": stage extrapolation, run directory") == 1, log
    got, expected = (read_table(table_path(d, "smoke")) for d in (results, tmp_path / "reference"))
    key = list(RUN_KEY)
    pd.testing.assert_frame_equal(got.sort_values(key).reset_index(drop=True),
                                  expected.sort_values(key).reset_index(drop=True))

    # A worker for another grid on the same study is refused before it runs anything.
    other = [arg if arg != "1" else "2" for arg in command[3:]]
    assert genil_main(other) == 2
    assert "holds another grid" in capsys.readouterr().err
    assert len(_study(url, "grid").trials) == len(study.trials)


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except OSError:
        return False


def test_the_embedded_server_of_a_killed_test_run_is_stopped(tmp_path):
    """What the session's ``postgres`` fixture does, in a process SIGKILLed as a timed-out test run would be."""
    directory = Path(tempfile.mkdtemp(prefix="genil-postgres-")) / "data"
    session = ("import sys, time; from pathlib import Path; import postgres_server; "
               "postgres_server.start_watched(Path(sys.argv[1])); print('up', flush=True); time.sleep(600)")
    run = subprocess.Popen([sys.executable, "-c", session, str(directory)], cwd=ROOT / "tests", env=_env(),
                           stdout=subprocess.PIPE, text=True)
    try:
        assert run.stdout.readline().strip() == "up"
        server = int((directory / "postmaster.pid").read_text().split()[0])
        assert _alive(server)
    finally:
        run.kill()
        run.wait()
    deadline = time.monotonic() + 60
    while (_alive(server) or directory.parent.exists()) and time.monotonic() < deadline:
        time.sleep(0.2)
    stopped, deleted = not _alive(server), not directory.parent.exists()
    if not stopped:  # the failure below must not leave a server behind either
        db.stop(directory)
    shutil.rmtree(directory.parent, ignore_errors=True)
    assert stopped, "the PostgreSQL server outlived the killed test run"
    assert deleted, "its data directory was left behind"


def _completed(url: str) -> list:
    try:
        return _study(url).get_trials(states=(TrialState.COMPLETE,))
    except KeyError:  # not created yet
        return []


def test_a_lost_database_is_one_line_without_thread_tracebacks(postgres, run_cache, tmp_path, processes):
    """`genil db stop` mid-sweep: the worker's stderr is the one documented line (Optuna's heartbeat thread,
    which meets the loss first, ends quietly)."""
    url = postgres.database("sweep_lost")
    command = _worker(run_cache, tmp_path / "results", "--trials", "20", "--seeds", "2", "--heldout-seeds", "0",
                      "--heartbeat", "1", "--storage", url, "--quiet")
    worker = _spawn(processes, command, tmp_path / "worker.log")
    try:
        deadline = time.monotonic() + 120
        while not _completed(url):
            assert worker.poll() is None and time.monotonic() < deadline, worker.log.read_text()[-2000:]
            time.sleep(0.2)
        time.sleep(1.5)  # mid-trial, with heartbeats in flight
        postgres.stop()
        assert worker.wait(timeout=120) == 2
    finally:
        if worker.poll() is None:
            worker.kill()
        postgres.start()
    err = worker.log.read_text()
    assert err.count("\n") == 1 and err.startswith("error: lost the connection to the Optuna storage"), err


@pytest.mark.slow  # ~20 s; the grid-workers test above shares a study on postgres, the sweep's test the launcher
def test_the_local_launcher_submits_workers_that_run_every_cell_once(postgres, run_cache, tmp_path, capsys):
    """`grid --launcher local --workers 2`: the submission path a SLURM job array takes, with submitit's local
    executor; the two workers share the study, every cell runs once, and the table equals a one-process run."""
    url = postgres.database("grid_launched")
    results, launches = tmp_path / "results", tmp_path / "launches"
    specs = expand(["halfcheetah"], ["genil", "trex"], [0, 1], "smoke", FAST[1::2])
    run_grid(specs, GridOptions(stage="extrapolation", results_dir=tmp_path / "reference",
                                cache_dir=_fresh_cache(tmp_path / "reference-cache"), quiet=True))
    code = genil_main(["grid", *GRID, "--storage", url, "--study-name", "launched", "--launcher", "local",
                       "--workers", "2", "--launch-dir", str(launches), "--cache-dir", str(run_cache),
                       "--results-dir", str(results), "--heartbeat", "2", "--quiet"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert f"2 workers ran {len(specs)} of {len(specs)} cells of study 'launched'" in out
    assert "submitted 2 workers (local)" in err and len(list(launches.glob("*/*_result.pkl"))) == 2
    study = _study(url, "launched")
    complete = sorted(t.user_attrs["cell"] for t in study.get_trials(states=(TrialState.COMPLETE,)))
    assert complete == sorted(spec.label() for spec in specs), "every cell exactly once"
    got, expected = (read_table(table_path(d, "smoke")) for d in (results, tmp_path / "reference"))
    key = list(RUN_KEY)
    pd.testing.assert_frame_equal(got.sort_values(key).reset_index(drop=True),
                                  expected.sort_values(key).reset_index(drop=True))


@pytest.mark.parametrize(("extra", "message"), [
    (["--launcher", "local"], "--launcher starts workers that share a study: give --storage URL"),
    (["--launcher", "slurm", "--storage", "sqlite:///x.db"], "--launcher slurm needs --slurm-partition NAME"),
])
def test_a_launch_without_its_settings_is_refused(extra, message, tmp_path, capsys):
    code = genil_main(["grid", *GRID, *extra, "--results-dir", str(tmp_path / "r"), "--cache-dir", str(tmp_path / "c")])
    assert code == 2 and message in capsys.readouterr().err


def test_a_sweep_summary_on_a_server_without_a_sweep_creates_nothing(postgres, tmp_path, capsys):
    """A summary is a view: on a database where no sweep ran it says so and leaves the database without tables."""
    import sqlalchemy

    from ablations.sweep import main as sweep_main

    url = postgres.database("no_sweep_here")
    code = sweep_main(["summary", "--task", "halfcheetah", "--storage", url, "--results-dir", str(tmp_path / "r"),
                       "--cache-dir", str(tmp_path / "c"), "--quiet"])
    assert code == 2 and "holds no Optuna study tables, so no sweep ran there" in capsys.readouterr().err
    engine = sqlalchemy.create_engine(url)
    try:
        with engine.connect() as connection:
            assert sqlalchemy.inspect(connection).get_table_names() == []
    finally:
        engine.dispose()
