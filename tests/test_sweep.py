"""``python -m ablations.sweep``: search space, trial loop, storage, workers, held-out check and summary.

The end-to-end tests run the real code path (``genil.runs.runner.execute`` on the
smoke-preset HalfCheetah demos of the session cache) with fewer snippet
pairs and one reward epoch per run, so a trial costs a second or two.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pandas as pd
import pytest
from optuna.storages.journal import JournalFileBackend
from optuna.trial import FixedTrial, TrialState

from ablations import sweep
from genil.core.genetic import GeneticSelectionError
from genil.infra.errors import ConfigError, DataError, GenilError
from genil.infra.progress import make_log
from genil.infra.results import PARAMETERS_FILE, read_parameters, with_parameters
from genil.infra.studies import HEARTBEAT_ATTR
from genil.methods.registry import resolve_config

ROOT = Path(__file__).resolve().parent.parent
# One demonstrator (the committed fixture's, demonstrator 0) serves every seed, so no test trains another.
FAST = ["--set", "snippets.n_pairs=100", "--set", "reward.epochs=1", "--set", "demos.n_demonstrators=1"]
STUDY = "genil-sweep-halfcheetah-extrapolation-smoke"


@pytest.fixture(scope="session")
def sweep_cache(cache_dir, halfcheetah_demos):
    """The session cache with the smoke HalfCheetah demos already recorded."""
    return cache_dir


def _args(cache, results, *extra):
    return ["--task", "halfcheetah", "--preset", "smoke", "--cache-dir", str(cache), "--results-dir", str(results),
            *FAST, *extra]


def _worker(cache, results, *extra) -> list[str]:
    return [sys.executable, "-m", "ablations.sweep", *_args(cache, results, *extra)]


def _env():
    return {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _journal_study(path: Path, name: str = STUDY):
    return optuna.load_study(study_name=name, storage=optuna.storages.JournalStorage(JournalFileBackend(str(path))))


def _finished(study):
    return study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED))


def kill_mid_trial(load_study, workers: list[subprocess.Popen], timeout: float = 300) -> tuple[dict, int]:
    """SIGKILL the worker of a RUNNING trial that has finished one of its seeds; returns the completed trials then.

    ``load_study``: a fresh view of the shared study on each call (None, or KeyError, until it exists). The
    worker is frozen (SIGSTOP) before the trial's state is read again, so the trial cannot end between that
    look and the kill; if it had ended already, the worker goes on (SIGCONT) and another trial is awaited.
    """
    by_pid = {w.pid: w for w in workers}
    deadline = time.monotonic() + timeout  # generous: the machine may be shared
    while time.monotonic() < deadline and all(w.poll() is None for w in workers):
        try:
            study = load_study()
        except KeyError:  # not created yet
            study = None
        if study is None:
            time.sleep(0.2)
            continue
        complete = study.get_trials(states=(TrialState.COMPLETE,))
        for trial in study.get_trials(states=(TrialState.RUNNING,)):
            pid = int(trial.user_attrs.get("worker", ":0").rsplit(":", 1)[1])
            if complete and trial.intermediate_values and pid in by_pid:
                by_pid[pid].send_signal(signal.SIGSTOP)
                try:
                    running = load_study().trials[trial.number].state == TrialState.RUNNING
                except BaseException:
                    by_pid[pid].send_signal(signal.SIGCONT)  # never leave a frozen worker behind a failing look
                    raise
                if running:
                    by_pid[pid].send_signal(signal.SIGKILL)
                    by_pid[pid].wait(timeout=30)
                    return {t.number: (t.value, t.params) for t in complete}, trial.number
                by_pid[pid].send_signal(signal.SIGCONT)
        time.sleep(0.05)
    pytest.fail("no worker was mid-trial before the study ended or the time ran out")


# ----------------------------------------------------------------------------
# Search space


@pytest.mark.parametrize("objective, expected", [("extrapolation", 0.9), ("extrapolation_common_length", 0.3),
                                                  ("policy", 1.5)])
def test_each_objective_reads_its_own_metric_of_its_stage(objective, expected):
    rows = pd.DataFrame({"stage": ["extrapolation", "extrapolation", "policy", "policy"],
                         "metric": ["spearman", "spearman_common_length", "normalized_score", "normalized_score"],
                         "value": [0.9, 0.3, 1.0, 2.0]})
    assert sweep.objective_value(rows, objective) == pytest.approx(expected)
    assert math.isnan(sweep.objective_value(rows[rows["stage"] == "policy"], "extrapolation_common_length"))


def test_default_space_samples_valid_configs():
    space = sweep.parse_space()
    assert list(space) == list(sweep.DEFAULT_PARAMS)
    assert (space["n_offspring"].low, space["n_offspring"].high) == (2, 48)
    assert (space["n_ranks"].low, space["n_ranks"].high) == (2, 10)
    assert space["crossover_step"].log and (space["crossover_step"].low, space["crossover_step"].high) == (1, 50)
    assert (space["p_mutation"].low, space["p_mutation"].high) == (0.0, 0.3)
    params = sweep.sample_genil_params(
        FixedTrial({"n_offspring": 48, "n_ranks": 10, "crossover_step": 50, "p_mutation": 0.3}), space)
    overrides = sweep.params_to_overrides(params)
    config = resolve_config("smoke", "halfcheetah", overrides)
    assert (config.genetic.n_offspring, config.genetic.n_ranks, config.genetic.crossover_step) == (48, 10, 50)
    assert config.genetic.p_mutation == 0.3


def test_space_option_narrows_widens_and_enables_optional_params():
    space = sweep.parse_space(["K=4:24", "snippet_length=30:90", "p_mutation=0:0.1"])
    assert (space["n_offspring"].low, space["n_offspring"].high) == (4, 24)
    assert "snippet_length" in space and "p_crossover" not in space
    overrides = sweep.params_to_overrides({"snippet_length": 90, "p_crossover": 0.75})
    assert overrides == ["genetic.p_crossover=0.75", "snippets.max_length=90", "snippets.min_length=30"]
    config = resolve_config("smoke", "halfcheetah", overrides)
    assert (config.snippets.min_length, config.snippets.max_length) == (30, 90)


@pytest.mark.parametrize(
    ("ranges", "params", "message"),
    [
        (["n_ranks=8:4"], None, "low 8 > high 4"),
        (["foo=1:2"], None, "unknown sweep parameter 'foo'"),
        ([], ["n_offspring", "bar"], "unknown sweep parameter 'bar'"),
        (["n_ranks=1:4"], None, "n_ranks must stay within [2, inf]"),
        (["p_mutation=0:1.5"], None, "p_mutation must stay within [0, 1]"),
        (["n_offspring=2.5:8"], None, "integer parameter"),
        (["crossover_step=0:8"], None, "crossover_step must stay within [1, inf]"),
        (["n_offspring=4"], None, "must look like NAME=LOW:HIGH"),
        (["n_offspring=a:b"], None, "must be numbers"),
    ],
)
def test_bad_space_is_a_clear_config_error(ranges, params, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        sweep.parse_space(ranges, params)


# ----------------------------------------------------------------------------
# The worker loop with a cheap stand-in objective (same loop, sampler, pruning as the real one)


def _fake_context(evaluate, **kwargs):
    return sweep.SweepContext("halfcheetah", "extrapolation", "smoke", (0, 1, 2), sweep.parse_space(), evaluate,
                              startup_trials=3, **kwargs)


def _fake_score(spec):
    params = dict(o.split("=") for o in spec.overrides)
    return -abs(int(params["genetic.n_offspring"]) - 12) / 48 - float(params["genetic.p_mutation"]) + 0.01 * spec.seed


def _run_fake(evaluate, n_trials=12, pruner="median"):
    ctx = _fake_context(evaluate)
    study = sweep.open_sweep_study(optuna.storages.InMemoryStorage(), "fake", ctx, pruner)
    report = sweep.run_worker(study, ctx, n_trials, make_log(quiet=True), heartbeat=5.0)
    return study, report


def test_study_is_reproducible_and_stops_at_the_trial_limit():
    first, report = _run_fake(_fake_score)
    second, _ = _run_fake(_fake_score)
    assert report.ran == 12 and len(_finished(first)) == 12 and len(first.trials) == 12
    assert [t.params for t in first.trials] == [t.params for t in second.trials]
    assert [t.value for t in first.trials] == [t.value for t in second.trials]
    assert len({tuple(sorted(t.params.items())) for t in first.trials}) == 12
    trial = first.trials[0]
    assert trial.user_attrs["seeds"] == [0, 1, 2]
    assert set(trial.user_attrs["overrides"]) == set(sweep.params_to_overrides(trial.params))
    assert trial.user_attrs["variant"].startswith("sweep:genetic.")
    assert list(trial.intermediate_values) == [0, 1, 2]


def test_nan_and_rejected_configurations_become_pruned_trials():
    def evaluate(spec):
        k = int(dict(o.split("=") for o in spec.overrides)["genetic.n_offspring"])
        if k % 3 == 0:
            raise GeneticSelectionError("genetic selection accepted 3 of 12 offspring")
        return float("nan") if k % 3 == 1 else 0.5

    study, _ = _run_fake(evaluate, n_trials=8, pruner="none")
    assert len(_finished(study)) == 8
    pruned = [t for t in study.trials if t.state == TrialState.PRUNED]
    assert pruned and all(t.user_attrs["pruned_reason"] for t in pruned)
    reasons = " ".join(t.user_attrs["pruned_reason"] for t in pruned)
    assert "GeneticSelectionError" in reasons or "nan" in reasons


def test_listed_demonstrators_are_used_in_turn_by_trial_and_heldout_seeds_and_stored_with_the_study():
    used = []

    def evaluate(spec):
        used.append((spec.seed, spec.demonstrator))
        return _fake_score(spec) if spec.overrides else 0.0  # the held-out check also runs the preset default

    ctx = _fake_context(evaluate, demonstrators=(7, 3))
    storage = optuna.storages.InMemoryStorage()
    study = sweep.open_sweep_study(storage, "listed", ctx, "none")
    sweep.run_worker(study, ctx, 2, make_log(quiet=True), heartbeat=5.0)
    assert used[:3] == [(0, 7), (1, 3), (2, 7)]
    used.clear()
    sweep.heldout_check(study, ctx, 2, make_log(quiet=True))
    assert sorted(set(used)) == [(1000, 7), (1001, 3)]
    assert sweep.context_from_study(study, _fake_context(evaluate)).demonstrators == (7, 3)
    with pytest.raises(GenilError, match=r"demonstrators: study has \[7, 3\], this command has None"):  # the same study name with the preset's demonstrators
        sweep.open_sweep_study(storage, "listed", _fake_context(evaluate), "none")
    default = _fake_context(evaluate)  # without the option: the preset's s mod n, and no new identity key
    assert default.spec(3, (), "default").demonstrator is None and "demonstrators" not in default.study_identity()


def test_a_broken_run_fails_loudly_and_leaves_no_running_trial():
    def evaluate(spec):
        raise DataError("demo file truncated")

    ctx = _fake_context(evaluate)
    study = sweep.open_sweep_study(optuna.storages.InMemoryStorage(), "broken", ctx, "none")
    with pytest.raises(DataError, match="truncated"):
        sweep.run_worker(study, ctx, 3, make_log(quiet=True), heartbeat=5.0)
    assert [t.state for t in study.trials] == [TrialState.FAIL]
    assert "DataError" in study.trials[0].user_attrs["fail_reason"]


def test_stale_running_trial_is_failed_after_the_grace_period_and_its_parameters_run_again():
    ctx = _fake_context(_fake_score)
    study = sweep.open_sweep_study(optuna.storages.InMemoryStorage(), "stale", ctx, "none")
    orphan = study.ask()  # a trial whose worker died after drawing its parameters: it never beats
    params = sweep.sample_genil_params(orphan, ctx.space)
    orphan.set_user_attr(HEARTBEAT_ATTR, 0)
    sweep.run_worker(study, ctx, 2, make_log(quiet=True), heartbeat=0.05, poll=0.05)
    assert study.trials[0].state == TrialState.FAIL
    assert len(_finished(study)) == 2 and len(study.trials) == 3
    rerun = [t for t in _finished(study) if t.params == params]
    assert len(rerun) == 1 and rerun[0].state == TrialState.COMPLETE
    notes = sweep.trial_rows(study, ctx).set_index("trial")["note"]
    assert notes[0].startswith("stale:") and f"run again as trial {rerun[0].number}" in notes[0]
    assert notes[rerun[0].number] == "re-run of stale trial 0"


def test_trial_past_the_limit_is_surplus_and_never_run():
    """Two workers can ask for the last slot at once; the later trial ends FAIL, marked surplus, unrun."""
    ran = []
    ctx = _fake_context(lambda spec: ran.append(spec) or _fake_score(spec))
    study = sweep.open_sweep_study(optuna.storages.InMemoryStorage(), "surplus", ctx, "none")
    report = sweep.run_worker(study, ctx, 2, make_log(quiet=True), heartbeat=5.0)
    assert report.ran == 2 and report.surplus == 0 and len(ran) == 2 * len(ctx.seeds)
    # A queued trial beyond the limit (e.g. a stale trial's parameters queued twice) is not run either.
    study.enqueue_trial(study.trials[0].params)
    objective = sweep.TrialObjective(ctx, 2, make_log(quiet=True), 5.0)
    study.optimize(objective, n_trials=1, catch=(sweep.SurplusTrial,))
    late = study.trials[-1]
    assert late.state == TrialState.FAIL and late.user_attrs["surplus"] and len(ran) == 2 * len(ctx.seeds)
    study.enqueue_trial(study.trials[1].params)
    report = sweep.run_worker(study, ctx, 2, make_log(quiet=True), heartbeat=5.0)
    assert (report.ran, report.surplus) == (0, 1) and len(ran) == 2 * len(ctx.seeds)
    assert not study.get_trials(states=(TrialState.WAITING, TrialState.RUNNING)) and len(_finished(study)) == 2
    assert sweep.trial_rows(study, ctx)["note"].str.startswith("surplus:").sum() == 2


def test_sweep_and_studies_use_only_public_optuna_api():
    """No private Optuna attribute (``study._storage``, ``trial._trial_id``) in the sweep, the grid or the storages."""
    offenders = [f"{path.relative_to(ROOT)}:{number}: {line.strip()}"
                 for folder in ("ablations", "genil") for path in sorted((ROOT / folder).rglob("*.py"))
                 for number, line in enumerate(path.read_text().splitlines(), 1)
                 if "._storage" in line or "._trial_id" in line]
    assert not offenders, "\n".join(offenders)


# ----------------------------------------------------------------------------
# The real command


def test_sweep_command_writes_trial_table_heldout_and_summary(sweep_cache, tmp_path, capsys):
    results = tmp_path / "results"
    args = _args(sweep_cache, results, "--trials", "3", "--seeds", "2", "--heldout-seeds", "2", "--quiet")
    assert sweep.main(args) == 0
    table = pd.read_parquet(results / "smoke" / "sweep_trials.parquet")
    assert (results / "smoke" / "sweep_trials.csv").is_file()
    assert len(table) == 3 and set(table["state"]) <= {"COMPLETE", "PRUNED"}
    assert (table["seeds"] == "0,1").all() and table["param_n_offspring"].between(2, 48).all()
    summary = (results / "smoke" / "sweep_summary_extrapolation.md").read_text()
    assert "| halfcheetah |" in summary and "expected" in summary and "1000..1001" in summary
    assert "Parameter importance" in summary
    assert (results / "smoke" / "sweep_importance_extrapolation.png").stat().st_size > 1000
    assert "best configuration" in capsys.readouterr().out

    runs = pd.read_parquet(results / "sweeps" / "smoke" / "runs.parquet")  # sweep rows stay out of the main table
    assert not (results / "smoke" / "runs.parquet").exists()
    study = optuna.load_study(study_name=STUDY, storage=sweep.default_storage(results, "smoke"))
    heldout = study.user_attrs["heldout"]
    assert heldout["seeds"] == [1000, 1001] and heldout["trial"] == study.best_trial.number
    assert heldout["best_mean"] is not None and math.isfinite(heldout["best_mean"])
    best_rows = runs[(runs["variant"] == study.best_trial.user_attrs["variant"]) & (runs["metric"] == "spearman")]
    assert set(best_rows["seed"]) == {0, 1, 1000, 1001}
    # Each trial's runs set several fields at once; they carry them as typed parameter columns, never as a label.
    parameters = read_parameters(results / "sweeps" / "smoke" / PARAMETERS_FILE)
    best = with_parameters(best_rows, parameters)
    assert len(study.best_trial.params) >= 2 and str(parameters["genetic.n_offspring"].dtype) == "Int64"
    for name, value in study.best_trial.params.items():
        assert best[f"genetic.{name}"].unique().tolist() == [value], name

    # Running it again adds no trial (the study is complete) and the summary view reads it back.
    assert sweep.main(args) == 0
    capsys.readouterr()
    assert sweep.main(["summary", "--task", "halfcheetah", "--results-dir", str(results), "--cache-dir",
                       str(sweep_cache), "--quiet"]) == 0  # the study's own seeds, space and stored check
    assert "(seeds 1000..1001)" in capsys.readouterr().out
    assert len(optuna.load_study(study_name=STUDY, storage=sweep.default_storage(results, "smoke")).trials) == 3
    # The same study with another setup is refused, naming the difference.
    assert sweep.main(_args(sweep_cache, results, "--trials", "3", "--seeds", "3", "--quiet")) == 2
    assert "seeds: study has [0, 1]" in capsys.readouterr().err


@pytest.mark.slow  # the local-launcher sweep test runs two workers on one study too
def test_two_workers_share_one_sqlite_study(sweep_cache, tmp_path, processes):
    """Two workers started at once on the default embedded SQLite storage (the journal is tested below)."""
    results = tmp_path / "results"
    command = _worker(sweep_cache, results, "--trials", "4", "--seeds", "1", "--heldout-seeds", "0", "--heartbeat", "2")
    workers = [processes(command, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
               for _ in range(2)]
    outputs = [w.communicate(timeout=120) for w in workers]
    assert [w.returncode for w in workers] == [0, 0], [err[-2000:] for _, err in outputs]
    study = optuna.load_study(study_name=STUDY, storage=sweep.default_storage(results, "smoke"))
    finished = _finished(study)
    assert len(finished) == 4
    assert not [t for t in study.trials if t.state == TrialState.FAIL and not t.user_attrs.get("surplus")]
    assert not [t for t in study.trials if t.state == TrialState.RUNNING]
    assert len({tuple(sorted(t.params.items())) for t in finished}) == 4  # no duplicate configuration
    runs = pd.read_parquet(results / "sweeps" / "smoke" / "runs.parquet")  # no lost trial: every one has its rows
    assert {t.user_attrs["variant"] for t in finished if t.state == TrialState.COMPLETE} <= set(runs["variant"])
    table = pd.read_parquet(results / "smoke" / "sweep_trials.parquet")
    assert table["state"].isin(["COMPLETE", "PRUNED"]).sum() == 4


@pytest.mark.slow  # test_postgres kills a sweep worker on the cluster's storage too
def test_killed_worker_loses_only_its_running_trial(sweep_cache, tmp_path, processes):
    # Own run cache (the demos are shared): trials that earlier tests already ran would finish from
    # the cache in milliseconds, and the kill below would land after the trial it aimed at had ended.
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "demos").symlink_to(sweep_cache / "demos", target_is_directory=True)
    journal = tmp_path / "study.log"
    command = _worker(cache, tmp_path / "results", "--trials", "4", "--seeds", "2", "--heldout-seeds", "0",
                      "--storage", f"journal:{journal}", "--heartbeat", "0.5")
    worker = processes(command, cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        before, killed = kill_mid_trial(lambda: _journal_study(journal) if journal.exists() else None, [worker], 90)
    finally:
        if worker.poll() is None:
            worker.kill()
        worker.wait(timeout=30)
    assert worker.returncode == -signal.SIGKILL
    assert _journal_study(journal).trials[killed].state == TrialState.RUNNING, "the trial ended before the kill landed"

    restart = subprocess.run(command, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
    assert restart.returncode == 0, restart.stderr[-2000:]
    study = _journal_study(journal)
    assert len(_finished(study)) == 4
    for number, (value, params) in before.items():  # every completed trial is still there, unchanged
        assert study.trials[number].state == TrialState.COMPLETE
        assert (study.trials[number].value, study.trials[number].params) == (value, params)
    failed = [t for t in study.trials if t.state == TrialState.FAIL]
    assert [t.number for t in failed] == [killed]
    rerun = [t for t in _finished(study) if t.params == failed[0].params]  # the killed trial's parameters, run again
    assert len(rerun) == 1
    notes = pd.read_parquet(tmp_path / "results" / "smoke" / "sweep_trials.parquet").set_index("trial")["note"]
    assert notes[failed[0].number].startswith("stale:") and notes[rerun[0].number] == f"re-run of stale trial {failed[0].number}"
    assert "marked FAIL" in restart.stderr


def test_bad_input_is_one_error_line_and_exit_2(tmp_path, capsys):
    base = ["--task", "halfcheetah", "--results-dir", str(tmp_path), "--cache-dir", str(tmp_path / "cache")]
    cases = [
        (["--space", "n_ranks=8:4"], "low 8 > high 4"),
        (["--space", "bogus=1:2"], "unknown sweep parameter 'bogus'"),
        (["--params", "bogus"], "unknown sweep parameter 'bogus'"),
        (["--task", "pong"], "unknown task 'pong'"),
        (["--trials", "0"], "--trials must be >= 1"),
        (["--demonstrators", "1", "1"], "--demonstrators must be distinct seeds >= 0"),
        (["--storage", "journal:/proc/no/such/dir/log"], "cannot open Optuna storage"),
    ]
    for extra, message in cases:
        assert sweep.main([*base, *extra]) == 2, extra
        err = capsys.readouterr().err
        assert err.startswith("error:") and message in err, (extra, err)
        assert "Traceback" not in err
    assert not list(tmp_path.glob("smoke/*.parquet"))


def test_unreachable_storage_url_exits_2(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "ablations.sweep", "--task", "halfcheetah", "--results-dir", str(tmp_path),
         "--storage", "postgresql://nouser@127.0.0.1:1/x"],
        cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 2
    assert "error: cannot open Optuna storage 'postgresql://nouser@127.0.0.1:1/x'" in result.stderr
    assert "Traceback" not in result.stderr


def test_the_local_launcher_runs_the_sweep_in_two_workers_on_one_study(sweep_cache, tmp_path, capsys):
    """`run --launcher local --workers 2`: each submitted worker runs this sweep on the shared storage (here the
    default SQLite file); together they finish the study's trials once each."""
    results, launches = tmp_path / "results", tmp_path / "launches"
    argv = _args(sweep_cache, results, "--trials", "4", "--seeds", "1", "--heldout-seeds", "0", "--heartbeat", "2",
                 "--quiet", "--launcher", "local", "--workers", "2", "--launch-dir", str(launches))
    from ablations.sweep.cli import worker_argv

    assert worker_argv(argv) == _args(sweep_cache, results, "--trials", "4", "--seeds", "1", "--heldout-seeds",
                                            "0", "--heartbeat", "2", "--quiet")
    assert sweep.main(argv) == 0, capsys.readouterr().err
    assert "submitted 2 workers (local)" in capsys.readouterr().err
    assert len(list(launches.glob("*/*_result.pkl"))) == 2
    study = optuna.load_study(study_name=STUDY, storage=sweep.default_storage(results, "smoke"))
    finished = _finished(study)
    assert len(finished) == 4 and len({tuple(sorted(t.params.items())) for t in finished}) == 4
    assert not [t for t in study.trials if t.state == TrialState.RUNNING]
