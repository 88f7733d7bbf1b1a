"""Reliability: SIGKILLed runs resume to the same tidy table, same seed gives the same rows.

* Kill points (default run): while the reward is being learned (a real
  ``python -m genil run`` subprocess, killed as soon as its log shows the first
  finished epoch) and while a results table is being written (a subprocess
  upserting a large table in a loop, killed while its temporary file exists).
  Slow-marked: while the demonstrator trains and while PPO trains.
* Determinism: GenIL from the committed fixture in two fresh ``python -m genil``
  processes gives identical rows, points and weights.
* Corrupted cache entries are recomputed, never trusted. (Bad input that is
  refused: ``tests/test_bad_inputs.py``.)

Every run here uses the committed demo fixture (``tests/data``) pre-seeded in
a fresh cache, so no demonstrator is trained outside the slow tests.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import runpy
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from stable_baselines3 import PPO

from genil.core.data import DemoSet
from genil.core.reward.model import RewardModel
from genil.infra.results import (
    PARAMETERS_FILE,
    POINT_COLUMNS,
    POINTS_FILE,
    RUN_COLUMNS,
    RUN_KEY,
    read_parameters,
    read_table,
    table_path,
    upsert,
)
from genil.runs.run_spec import RunSpec, resolve_run
from genil.runs.runner import execute
from tools import regression_guard as guard

ROOT = Path(__file__).resolve().parent.parent
TASK = "halfcheetah"
#: atomic_write's temporary names: ".<stem>.<random>.tmp<suffix>" beside the target. No reader opens them.
TEMPORARY = re.compile(r"^\.[^/]*\.tmp(\.[A-Za-z0-9]+)?$")


# ----------------------------------------------------------------------------- helpers


@dataclass(frozen=True)
class Workspace:
    root: Path

    @property
    def cache(self) -> Path:
        return self.root / "cache"

    @property
    def results(self) -> Path:
        return self.root / "results"

    def argv(self, *args: str) -> list[str]:
        return [*args, "--cache-dir", str(self.cache), "--results-dir", str(self.results), "--quiet"]

    def runs(self) -> pd.DataFrame:
        return read_table(table_path(self.results, "smoke"))

    def points(self) -> pd.DataFrame:
        return read_table(table_path(self.results, "smoke", POINTS_FILE), POINT_COLUMNS)


def workspace(root: Path) -> Workspace:
    """A fresh cache holding the committed HalfCheetah demo fixture (checksum verified), and a results dir."""
    space = Workspace(Path(root))
    guard.seeded_cache(f"{TASK}_smoke", space.cache)
    return space


def _env() -> dict[str, str]:
    """This environment with the repository importable (it need not be pip-installed)."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}


_STARTED: list[subprocess.Popen] = []


@pytest.fixture(autouse=True)
def _no_process_outlives_its_test():
    """Every process a test here starts (:func:`spawn`, :func:`start`) is killed, with its group, when it ends."""
    yield
    while _STARTED:
        process = _STARTED.pop()
        try:
            os.killpg(process.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        process.wait(timeout=30)


def start(command: list[str], **kwargs) -> subprocess.Popen:
    """``subprocess.Popen`` in a session of its own, killed when the test ends."""
    process = subprocess.Popen(command, start_new_session=True, **kwargs)
    _STARTED.append(process)
    return process


def spawn(argv: list[str], log_dir: Path) -> subprocess.Popen:
    """``python -m genil ARGV`` in a new process (output to files, so no pipe can fill up)."""
    log_dir.mkdir(parents=True, exist_ok=True)
    process = start([sys.executable, "-m", "genil", *argv], cwd=ROOT, env=_env(),
                    stdout=open(log_dir / "stdout", "w"), stderr=open(log_dir / "stderr", "w"))
    process.log_dir = log_dir  # type: ignore[attr-defined]
    return process


def _stderr_tail(process: subprocess.Popen) -> str:
    log_dir = getattr(process, "log_dir", None)
    return "" if log_dir is None else "\nstderr:\n" + (log_dir / "stderr").read_text()[-3000:]


def finish(*runs: tuple[list[str], Path], timeout: float = 600.0) -> None:
    """Run ``python -m genil`` for each (argv, log_dir) side by side, each in a fresh process; all must exit 0.

    Reruns and reference runs are fresh processes, as after a real kill (and so that nothing this
    long-lived test process did earlier can touch their numbers).
    """
    processes = [spawn(argv, log_dir) for argv, log_dir in runs]
    for process in processes:
        assert process.wait(timeout=timeout) == 0, f"{process.args} exited {process.returncode}" + _stderr_tail(process)


def kill_when(process: subprocess.Popen, ready: Callable[[], bool], what: str, timeout: float = 120.0) -> None:
    """SIGKILL ``process`` as soon as ``ready()`` holds; fail if it ends (or times out) first."""
    deadline = time.monotonic() + timeout
    while not ready():
        if process.poll() is not None:
            pytest.fail(f"the process ended (exit {process.returncode}) before {what}; it could not be killed there"
                        + _stderr_tail(process))
        if time.monotonic() > deadline:
            process.kill()
            process.wait()
            pytest.fail(f"timed out waiting for {what}" + _stderr_tail(process))
        time.sleep(0.002)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert process.returncode == -signal.SIGKILL


def file_contains(path: Path, pattern: str) -> Callable[[], bool]:
    regex = re.compile(pattern)
    return lambda: path.is_file() and bool(regex.search(path.read_text()))


def check_no_corrupt_files(*roots: Path) -> list[Path]:
    """Open every file a reader would trust; return the leftover temporary files (which no reader opens)."""
    leftovers = []
    for root in roots:
        for path in sorted(p for p in Path(root).rglob("*") if p.is_file()):
            name = path.name
            if TEMPORARY.match(name):
                leftovers.append(path)
            elif name.endswith(".json"):
                json.loads(path.read_text())
            elif name == "reward.pt":
                RewardModel.load(path)
            elif name.endswith(".zip"):
                PPO.load(path)
            elif name == POINTS_FILE:
                read_table(path, POINT_COLUMNS)
            elif name == PARAMETERS_FILE:
                read_parameters(path)
            elif name.endswith(".parquet"):
                read_table(path)
            elif name.endswith(".csv"):
                pd.read_csv(path)
            elif name == "demos.npz":
                DemoSet.load(path)
    return leftovers


def assert_same_table(got: pd.DataFrame, expected: pd.DataFrame) -> None:
    assert not expected.empty
    pd.testing.assert_frame_equal(got.reset_index(drop=True), expected.reset_index(drop=True))


# ----------------------------------------------------------------------------- SIGKILL


FIT_OVERRIDES = ("reward.epochs=8",)  # ~0.5 s per epoch: the kill after epoch 1 lands well inside the fit


@pytest.mark.slow  # ~15 s; test_pipeline's killed-run test resumes a stage in the default suite
def test_sigkill_during_reward_learning_then_rerun_equals_an_uninterrupted_run(tmp_path):
    killed = workspace(tmp_path / "killed")
    argv = killed.argv("run", "--task", TASK, "--method", "genil", "--seed", "0", "--preset", "smoke",
                       *(f"--set={o}" for o in FIT_OVERRIDES))
    spec = RunSpec(TASK, "genil", 0, "smoke", FIT_OVERRIDES, demonstrator=guard.fixture(f"{TASK}_smoke")["demo_seed"])
    directory = resolve_run(spec, killed.cache).directory

    process = spawn(argv, tmp_path / "proc")
    kill_when(process, file_contains(directory / "log.txt", r"epoch 1/8\b"), "the first reward epoch finished")
    log = (directory / "log.txt").read_text()
    assert "epoch 8/8" not in log, f"killed too late: the fit had finished\n{log}"
    assert not (directory / "fit.json").exists() and not (directory / "reward.pt").exists()
    assert not table_path(killed.results, "smoke").exists(), "no rows before the run finished"
    check_no_corrupt_files(killed.cache, killed.results)

    reference = workspace(tmp_path / "reference")
    # the rerun resumes (here: refits) and writes the rows; the reference is never interrupted
    finish((argv, tmp_path / "rerun"), (reference.argv(*argv[: argv.index("--cache-dir")]), tmp_path / "ref"))
    assert_same_table(killed.runs(), reference.runs())
    assert_same_table(killed.points(), reference.points())
    assert check_no_corrupt_files(killed.cache, killed.results) == [], "the atomic writers leave no temporary file"


WRITER = r'''
import sys

import numpy as np
import pandas as pd

from genil.infra.results import RUN_COLUMNS, RUN_KEY, upsert


def rows(n, version):
    """n tidy rows with distinct keys, every value equal to ``version``."""
    i = np.arange(n)
    return pd.DataFrame({"preset": "smoke", "task": "halfcheetah", "method": "genil", "variant": "default",
                         "demonstrator": 0, "seed": i // 10, "trial": i % 10, "stage": "extrapolation", "metric": "spearman",
                         "value": float(version), "config_hash": "c0ffee", "code_version": "test"},
                        columns=list(RUN_COLUMNS))


if __name__ == "__main__":
    path, n, version = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    while True:
        upsert(path, rows(n, version), RUN_KEY, RUN_COLUMNS)
        print(version, flush=True)
        version += 1
'''
N_ROWS = 100_000  # ~1 s per upsert (read, merge, sort, parquet + csv): wide windows to be killed in


def _versions(frame: pd.DataFrame) -> set[float]:
    return set(frame["value"].unique())


def test_sigkill_while_writing_a_results_table_keeps_a_readable_table(tmp_path):
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    rows = runpy.run_path(str(script))["rows"]
    path = table_path(tmp_path / "results", "smoke")
    upsert(path, rows(N_ROWS, 0), RUN_KEY, RUN_COLUMNS)
    version = 1
    for suffix in (".parquet", ".csv", ".parquet"):  # killed inside the table's write, then inside its CSV view's
        before = _versions(read_table(path))
        process = start([sys.executable, str(script), str(path), str(N_ROWS), str(version)], cwd=ROOT,
                        stdout=subprocess.DEVNULL, env=_env())
        temporary = f".{path.stem}.*.tmp{suffix}"
        known = set(path.parent.glob(temporary))
        kill_when(process, lambda t=temporary, k=known: bool(set(path.parent.glob(t)) - k),
                  f"a temporary {suffix} file being written")
        table = read_table(path)  # never corrupt: the old table, or (if the rename won the race) the new one
        assert len(table) == N_ROWS and len(_versions(table)) == 1, "one complete version, never a mix"
        assert _versions(table) <= before | {float(version)}
        view = pd.read_csv(path.with_suffix(".csv"))
        assert len(view) == N_ROWS and len(_versions(view)) == 1
        version += 1
    leftovers = check_no_corrupt_files(path.parent)
    assert leftovers and all(TEMPORARY.match(p.name) for p in leftovers), "killed writes leave only temp names"

    final = upsert(path, rows(N_ROWS, version), RUN_KEY, RUN_COLUMNS)  # the rerun (the dead writer's lock is gone)
    uninterrupted = tmp_path / "uninterrupted" / "runs.parquet"
    upsert(uninterrupted, rows(N_ROWS, 0), RUN_KEY, RUN_COLUMNS)
    expected = upsert(uninterrupted, rows(N_ROWS, version), RUN_KEY, RUN_COLUMNS)
    assert_same_table(read_table(path), expected)
    assert_same_table(final, expected)
    pd.testing.assert_frame_equal(pd.read_csv(path.with_suffix(".csv")), pd.read_csv(uninterrupted.with_suffix(".csv")))


@pytest.mark.slow
def test_sigkill_during_demonstrator_training_then_rerun_equals_an_uninterrupted_recording(tmp_path):
    """The resumed `demos` command records the same arrays as one never interrupted, run beside it on this CPU.

    (Bit-for-bit only within one machine: the committed fixture, recorded elsewhere, is compared by its
    structure; its arrays are compared by ``tools/refresh_floors.py --regenerate-fixtures``.)
    """
    def argv(cache: Path) -> list[str]:
        return ["demos", "--task", TASK, "--preset", "smoke", "--demo-seeds", str(guard.fixture(f"{TASK}_smoke")["demo_seed"]),
                "--cache-dir", str(cache), "--results-dir", str(cache.parent / "results"), "--quiet"]

    checkpoints = tmp_path / "killed" / "cache" / "demos" / TASK
    process = spawn(argv(tmp_path / "killed" / "cache"), tmp_path / "proc")
    kill_when(process, lambda: len(list(checkpoints.glob("*/checkpoints/update_*.zip"))) >= 3,
              "three demonstrator checkpoints saved", timeout=600)
    assert not list(checkpoints.glob("*/demos.npz"))
    finish((argv(tmp_path / "killed" / "cache"), tmp_path / "rerun"),
           (argv(tmp_path / "uninterrupted" / "cache"), tmp_path / "reference"))
    made = DemoSet.load(next(checkpoints.glob("*/demos.npz")))
    reference = DemoSet.load(next((tmp_path / "uninterrupted" / "cache" / "demos" / TASK).glob("*/demos.npz")))
    committed = DemoSet.load(guard.fixture_path(f"{TASK}_smoke"))
    assert (made.bad, made.good, made.unseen) == (reference.bad, reference.good, reference.unseen)
    for a, b in zip(made.trajectories, reference.trajectories, strict=True):
        np.testing.assert_array_equal(a.observations, b.observations)
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.rewards, b.rewards)
    assert (made.bad, made.good, made.unseen) == (committed.bad, committed.good, committed.unseen)
    assert [(t.checkpoint, len(t)) for t in made.trajectories] == [(t.checkpoint, len(t)) for t in committed.trajectories]
    check_no_corrupt_files(tmp_path / "killed" / "cache")


@pytest.mark.slow
def test_sigkill_during_ppo_then_rerun_equals_an_uninterrupted_run(tmp_path):
    killed = workspace(tmp_path / "killed")
    args = ["run", "--task", TASK, "--method", "trex", "--seed", "0", "--preset", "smoke", "--stage", "all",
            "--set", "policy.updates=40"]  # PPO long enough to log progress (every 5 s)
    spec = RunSpec(TASK, "trex", 0, "smoke", ("policy.updates=40",), demonstrator=guard.fixture(f"{TASK}_smoke")["demo_seed"])
    directory = resolve_run(spec, killed.cache).directory
    process = spawn(killed.argv(*args), tmp_path / "proc")
    kill_when(process, file_contains(directory / "log.txt", rf"PPO {TASK}: \d+/40 updates"), "PPO progress", 300)
    assert (directory / "fit.json").is_file() and not (directory / "policy_0.json").exists()
    reference = workspace(tmp_path / "reference")
    finish((killed.argv(*args), tmp_path / "rerun"), (reference.argv(*args), tmp_path / "ref"))
    assert_same_table(killed.runs(), reference.runs())
    assert check_no_corrupt_files(killed.cache, killed.results) == []


# ----------------------------------------------------------------------------- determinism


@pytest.mark.slow  # ~10 s; test_pipeline's test_same_seed_same_rows checks the same in one process
def test_same_seed_same_rows_in_two_fresh_processes(tmp_path):
    """GenIL (GA + reward learning + extrapolation) from the committed fixture, twice: identical rows and weights."""
    args = ("run", "--task", TASK, "--method", "genil", "--seed", "3", "--demo-seed", str(guard.fixture(f"{TASK}_smoke")["demo_seed"]))
    first, second, other = (workspace(tmp_path / name) for name in ("first", "second", "other"))
    finish((first.argv(*args), tmp_path / "p1"), (second.argv(*args), tmp_path / "p2"))
    assert_same_table(second.runs(), first.runs())
    assert_same_table(second.points(), first.points())
    theirs = RewardModel.load(next(second.cache.rglob("reward.pt"))).state_dict()
    for name, tensor in RewardModel.load(next(first.cache.rglob("reward.pt"))).state_dict().items():
        assert torch.equal(tensor, theirs[name]), name
    execute(RunSpec(TASK, "genil", 4, "smoke"), "extrapolation", results_dir=other.results, cache_dir=other.cache,
            quiet=True)
    assert not np.array_equal(other.points()["predicted_return"], first.points()["predicted_return"]), "seeds matter"


# ----------------------------------------------------------------------------- corrupted cache entries


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A finished T-REX extrapolation run on the fixture (workspace root, RunResult)."""
    space = workspace(tmp_path_factory.mktemp("finished"))
    return space, execute(RunSpec(TASK, "trex", 0, "smoke"), "extrapolation", results_dir=space.results,
                          cache_dir=space.cache, quiet=True)


@pytest.mark.parametrize("name", ["reward.pt", "fit.json", "extrapolation.json"])
def test_a_corrupted_cache_entry_is_recomputed_not_trusted(finished_run, tmp_path, name):
    original, first = finished_run
    space = Workspace(tmp_path / "copy")
    shutil.copytree(original.root, space.root)
    directory = space.root / first.directory.relative_to(original.root)
    target = directory / name
    target.write_bytes(target.read_bytes()[: target.stat().st_size // 2])  # truncated, as by a full disk
    again = execute(first.spec, "extrapolation", results_dir=space.results, cache_dir=space.cache, quiet=True)
    assert_same_table(again.rows, first.rows)
    check_no_corrupt_files(directory)  # the truncated file was replaced by a valid one
    if name == "extrapolation.json":
        assert again.cached_stages == ["fit"], "the truncated extrapolation.json is not reported as cached"
        assert json.loads(target.read_text()) == json.loads((first.directory / name).read_text())
    else:
        assert "fit" not in again.cached_stages
        said = "fit.json is corrupt (unreadable" if name == "fit.json" else "is unreadable or incomplete; fitting again"
        assert said in (directory / "log.txt").read_text()
        fresh, before = RewardModel.load(directory / "reward.pt").state_dict(), first.directory / "reward.pt"
        for key, tensor in RewardModel.load(before).state_dict().items():
            assert torch.equal(tensor, fresh[key])


WORKER_POOL_SCRIPT = """
import time

from genil.infra.workers import WorkerPool, in_worker

if __name__ == "__main__":
    pool = WorkerPool(2, 1)
    futures = [pool.submit(in_worker, time.sleep, 300) for _ in range(2)]
    deadline = time.time() + 120
    while len(pool.pids()) < 2 and time.time() < deadline:
        time.sleep(0.1)
    print(" ".join(map(str, sorted(pool.pids()))), flush=True)
    time.sleep(300)
"""


def _children(pid: int) -> list[int]:
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                if int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    found.append(int(entry))
            except (OSError, IndexError, ValueError):
                pass
    return found


def _running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads the process table from /proc (Linux)")
def test_sigkill_to_the_grid_process_leaves_none_of_its_processes(tmp_path):
    """The pool's workers are children of the forkserver, so nothing tells them the grid process died; each
    watches it and ends within a second, and the forkserver and resource tracker end with it."""
    script = tmp_path / "pool.py"
    script.write_text(WORKER_POOL_SCRIPT)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    workers, helpers = [], []
    try:
        workers = [int(pid) for pid in parent.stdout.readline().split()]
        helpers = _children(parent.pid)  # the forkserver and the resource tracker
        assert len(workers) == 2 and helpers
        parent.kill()
        parent.wait()
        deadline = time.time() + 10
        while time.time() < deadline and any(_running(pid) for pid in workers + helpers):
            time.sleep(0.2)
        assert not [pid for pid in workers + helpers if _running(pid)], "a process of the grid outlived it"
    finally:  # whatever outlived the grid process (a failing run) is ended here, not left behind
        for pid in [parent.pid, *_children(parent.pid), *workers, *helpers]:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
