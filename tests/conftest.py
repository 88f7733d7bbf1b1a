"""Shared fixtures. Nothing here reads a warm cache: demos are made in a fresh temporary one."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import tempfile
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd
import pytest
import torch

from genil.demos.training import load_or_create_demos, make_demo_sets
from genil.infra.progress import make_log
from genil.methods.registry import preset
from tools import regression_guard as guard

torch.set_num_threads(1)
# The suite checks the CPU path, determinism bit for bit included, on a GPU machine too (benchmarks/gpu_check.sh
# runs the GPU path); genil_main(--device ...) inside a test changes this only under monkeypatch.setenv.
os.environ["GENIL_DEVICE"] = "cpu"


def pytest_collection_modifyitems(config, items):
    """``GENIL_TEST_ORDER=reverse``: run the collected tests last to first.

    No test may rely on one that ran before it (tests that damage a shared cache entry use
    ``cache_copy``); running the suite in reverse shows it: ``GENIL_TEST_ORDER=reverse make test``.
    """
    order = os.environ.get("GENIL_TEST_ORDER", "")
    if order == "reverse":
        items.reverse()
    elif order:
        raise pytest.UsageError(f"GENIL_TEST_ORDER={order!r}: the one order it takes is 'reverse'")


class Postgres:
    """A real PostgreSQL server for the test session (pgserver); one database per test."""

    def __init__(self, server, directory: Path):
        self.server, self.directory = server, directory

    def database(self, name: str) -> str:
        """The URL of a new database ``name`` on this server."""
        from genil.infra import db

        return db.create_database(db.url(self.server), name)

    def stop(self) -> None:
        from genil.infra import db

        assert db.stop(self.directory)

    def start(self) -> None:
        self.server.ensure_postgres_running()


@pytest.fixture(scope="session")
def postgres():
    """A real PostgreSQL 16 (pgserver) in a temporary directory, stopped and deleted at the session's end,
    also when the test run is killed (a watchdog process: ``tests/postgres_server.py``).

    The PostgreSQL tests are part of the default suite: a server that cannot start fails them with the
    reason, it never skips them.
    """
    from postgres_server import start_watched

    from genil.infra.errors import GenilError

    # Not under pytest's temporary tree: that is kept private (0700) to the user, and when run as root
    # the server runs as user pgserver, which must reach its data directory.
    directory = Path(tempfile.mkdtemp(prefix="genil-postgres-")) / "data"
    try:
        server, watchdog = start_watched(directory)
    except GenilError as error:
        pytest.fail(f"the PostgreSQL tests need an embedded server (pip install -e '.[dev]'): {error}", pytrace=False)
    yield Postgres(server, directory)
    server.cleanup()
    watchdog.terminate()
    watchdog.wait()
    shutil.rmtree(directory.parent, ignore_errors=True)


@pytest.fixture
def processes():
    """``processes(command, **popen_kwargs)``: a ``subprocess.Popen`` in a session of its own, which is killed with
    every process it started (SIGKILL to its process group) when the test ends, whether it passed or failed."""
    started: list[subprocess.Popen] = []

    def spawn(command: list[str], **kwargs) -> subprocess.Popen:
        process = subprocess.Popen(command, start_new_session=True, **kwargs)
        started.append(process)
        return process

    yield spawn
    for process in started:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(process.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            process.wait(timeout=30)


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory):
    """A cache shared by the whole session, empty at its start."""
    return tmp_path_factory.mktemp("cache")


@pytest.fixture
def cache_copy(cache_dir, tmp_path):
    """``cache_copy(*entries)``: a private cache holding copies of these entries of the session cache.

    ``entries`` are paths in ``cache_dir`` (absolute or relative). Tests that damage a cache entry damage
    the copy, so the shared cache stays intact and the suite passes in any order.
    """
    def copy(*entries: Path) -> Path:
        private = tmp_path / "private-cache"
        for entry in entries:
            relative = Path(entry).resolve().relative_to(Path(cache_dir).resolve())
            shutil.copytree(cache_dir / relative, private / relative, dirs_exist_ok=True)
        return private

    return copy


@pytest.fixture(scope="session")
def halfcheetah_demo_pair(cache_dir):
    """The smoke-preset HalfCheetah demo sets of demonstrators 0 and 1: real PPO demonstrators, committed as the
    fixtures ``halfcheetah_smoke`` and ``halfcheetah_smoke_1`` (tests/data/manifest.json) and put where the demo
    cache expects them, so the suite does not spend ~4 CPU-minutes training them (test_demos.py and
    test_demonstrators.py train demonstrators). Their checkpoints are not committed: a test that needs them trains
    its own demonstrator."""
    for name in ("halfcheetah_smoke", "halfcheetah_smoke_1"):
        guard.seeded_cache(name, cache_dir)
    config = preset("smoke", "halfcheetah")
    return tuple(make_demo_sets([(config, 0), (config, 1)], cache_dir, quiet=True))


@pytest.fixture(scope="session")
def halfcheetah_demos(halfcheetah_demo_pair):
    """Demonstrator 0's smoke HalfCheetah demo set (a real PPO demonstrator)."""
    return halfcheetah_demo_pair[0]


@pytest.fixture(scope="session")
def halfcheetah_demos_1(halfcheetah_demo_pair):
    """Demonstrator 1's smoke HalfCheetah demo set: what odd seeds learn from."""
    return halfcheetah_demo_pair[1]


@pytest.fixture(scope="session")
def breakout_demos(cache_dir):
    """The real smoke-preset Breakout demo set (tiny CNN PPO demonstrator)."""
    return load_or_create_demos(preset("smoke", "breakout"), cache_dir, make_log(quiet=True), 0)[0]


# ----------------------------------------------------------------------------
# Results directories for the report / figure / ablation views.


class SmokeResults(NamedTuple):
    results_dir: Path
    cache_dir: Path
    crossover_argv: list[str]
    """The ``python -m ablations.crossover_size`` arguments that made the variant rows (rerun them: all cached)."""
    figures_dir: Path


@pytest.fixture(scope="session")
def smoke_results(tmp_path_factory, cache_dir, halfcheetah_demos, halfcheetah_demos_1) -> SmokeResults:
    """Real smoke runs on HalfCheetah: every method, seeds 0-1 (demonstrators 0-1), all stages; plus GenIL at
    crossover steps 3 and 9.

    ~30 s beyond the demo fixture (step 9 is the preset's own value, so those cells are cached).
    """
    from ablations import crossover_size
    from genil.runs.grid import GridOptions, expand, run_grid
    from paper_figures.__main__ import main as figures_main

    results = tmp_path_factory.mktemp("smoke_results")
    figures = tmp_path_factory.mktemp("smoke_figures")
    specs = expand(["halfcheetah"], ["genil", "trex", "drex", "bc"], [0, 1], "smoke")
    # Two worker processes: the suite's machine has two cores, and a cell's rows do not depend on the jobs.
    run_grid(specs, GridOptions(stage="all", results_dir=results, cache_dir=cache_dir, quiet=True), jobs=2)
    argv = ["--steps", "3", "9", "--seeds", "0", "1", "--results-dir", str(results), "--cache-dir", str(cache_dir),
            "--quiet"]
    assert crossover_size.main([*argv, "--jobs", "2"]) == 0  # the tests' reruns are cached: one process is quicker
    assert figures_main(["figure4", "--preset", "smoke", "--results-dir", str(results), "--out", str(figures)]) == 0
    return SmokeResults(results, cache_dir, argv, figures)


SYNTHETIC_MEANS = {"genil": 1.0, "trex": 0.5, "drex": 0.2, "bc": 0.0}
"""Synthetic normalised-score means per method: a clear, known ranking."""


@pytest.fixture(scope="session")
def synthetic_results(tmp_path_factory) -> Path:
    """Tidy tables with the real schema, preset ``small``: 2 tasks × 4 methods × 6 seeds (3 demonstrators) ×
    2 models (BC: 1)."""
    from genil.infra.results import RUN_COLUMNS, RUN_KEY, table_path, upsert

    rng = np.random.default_rng(0)
    rows = []
    for task, scale in (("halfcheetah", 1000.0), ("breakout", 10.0)):
        for method, mean in SYNTHETIC_MEANS.items():
            base = {"preset": "small", "task": task, "method": method, "variant": "default", "code_version": "synthetic"}
            for seed in range(6):
                run = {**base, "demonstrator": seed % 3, "seed": seed, "config_hash": f"{method}{seed}"}
                if method != "bc":
                    for metric in ("spearman", "kendall", "partial_spearman_length", "ratio"):
                        rows.append({**run, "trial": 0, "stage": "extrapolation", "metric": metric, "value": mean / 1.5})
                for trial in range(1 if method == "bc" else 2):
                    score = mean + 0.1 * rng.normal()
                    values = {"normalized_score": score, "return_mean": scale * score, "return_std": scale * 0.1,
                              "episode_length_mean": 1000.0}
                    rows += [{**run, "trial": trial, "stage": "policy", "metric": m, "value": v} for m, v in values.items()]
    results = tmp_path_factory.mktemp("synthetic_results")
    upsert(table_path(results, "small"), pd.DataFrame(rows, columns=list(RUN_COLUMNS)), RUN_KEY, RUN_COLUMNS)
    return results


def _markdown_tables(text: str) -> list[list[list[str]]]:
    """Every Markdown table in ``text`` as rows of stripped cells, the header first and the rule dropped."""
    tables, current = [], []
    for line in [*text.splitlines(), ""]:
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not all(set(c) <= set("-:") for c in cells):
                current.append(cells)
        elif current:
            tables.append(current)
            current = []
    return tables


@pytest.fixture
def markdown_tables():
    """``markdown_tables(text)``: the Markdown tables of a report, header row first."""
    return _markdown_tables
