"""The extrapolation regression guard: committed demo fixtures, floors, and the one comparison.

Shared by ``tests/test_regression_guard.py`` (the CI check and its sabotage
tests), ``tests/test_reliability.py`` and ``tests/refresh_floors.py`` (the
command that re-measures the floors). Not collected by pytest itself.

* ``tests/data/<task>_smoke_demos.npz``: demo sets written by
  ``python -m genil demos --task <task> --preset smoke``; ``tests/data/manifest.json``
  records the command, seeds, code version, demo cache key, size and sha256.
* :func:`seeded_cache` verifies a fixture's checksum and puts it where the
  demo cache expects it, so a run goes through the production path
  (:func:`genil.pipeline.runner.execute`: cache lookup, method ``fit``, extrapolation
  stage, tidy rows) without training a demonstrator.
* :func:`check_floors` is the guard's comparison; the real test and the
  sabotage tests both call it, so the sabotage tests prove that it can fail.
"""

from __future__ import annotations

import contextlib
import json
import math
import shutil
import tempfile
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from unittest import mock

import numpy as np

from genil.configuration.config import preset
from genil.core.tasks import get_task
from genil.infra.store import file_sha256
from genil.pipeline.demos import demos_dir, demos_key
from genil.pipeline.run_spec import RunSpec
from genil.pipeline.runner import execute

TESTS_DIR = Path(__file__).resolve().parent
DATA_DIR = TESTS_DIR / "data"
MANIFEST = DATA_DIR / "manifest.json"
FLOORS = TESTS_DIR / "regression_floors.toml"
PRESET = "smoke"
DEMONSTRATORS = {"halfcheetah": 0, "hopper": 2}
"""The demonstrator each fixture comes from; every guarded run of a task learns from it, whatever its seed.
Hopper's smoke demonstrator 0 collapses between its good demo and the end of training (its unseen set ranks
against checkpoint order, so no learner can pass a floor there), and on demonstrator 1 an untrained net ranks
T-REX's held-out pairs perfectly by luck (the zero-learning-rate sabotage would pass); demonstrator 2 has
neither problem (measured with tests/refresh_floors.py)."""


class FixtureError(AssertionError):
    """A committed fixture is missing, altered, or no longer matches the code's demo config."""


def manifest() -> dict:
    return json.loads(MANIFEST.read_text())


def fixture_path(task: str) -> Path:
    """The committed demo file of ``task``, after checking its size and sha256 against the manifest."""
    entries = manifest()["fixtures"]
    if task not in entries:
        raise FixtureError(f"no committed demo fixture for task {task!r} in {MANIFEST} (have: {', '.join(entries)})")
    entry = entries[task]
    path = DATA_DIR / entry["file"]
    if not path.is_file():
        raise FixtureError(f"committed demo fixture {path} is missing; restore it from git (see tests/data/README.md)")
    size, digest = path.stat().st_size, file_sha256(path)
    if size != entry["bytes"] or digest != entry["sha256"]:
        raise FixtureError(
            f"{path} does not match its manifest (sha256 {digest[:12]}…, {size} bytes; expected "
            f"{entry['sha256'][:12]}…, {entry['bytes']} bytes); restore it from git, or regenerate it and "
            "update tests/data/manifest.json and the floors (see tests/data/README.md)"
        )
    return path


def seeded_cache(task: str, cache_dir: Path) -> Path:
    """Put the verified fixture of ``task`` into ``cache_dir``'s demo cache; return the cached file.

    Fails if the preset's demo config now hashes to another key than the one
    the fixture was made under (the fixture would then be served for a config
    that did not make it): regenerate the fixture and refresh the floors.
    """
    source = fixture_path(task)
    config = preset(PRESET, task)
    key = demos_key(get_task(task), config.demos, DEMONSTRATORS[task])
    recorded = manifest()["fixtures"][task]["demos_key"]
    if key != recorded:
        raise FixtureError(
            f"the {PRESET} demo config of {task} now hashes to {key}, but {source.name} was made under {recorded}; "
            "the demo config or DEMOS_CODE_VERSION changed. Regenerate the fixture (tests/data/README.md) and "
            "refresh the floors (python tests/refresh_floors.py --write)"
        )
    target = demos_dir(cache_dir, get_task(task), config.demos, DEMONSTRATORS[task]) / "demos.npz"
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(source, target)
    return target


#: Not an extrapolation metric: the reward learner's accuracy on its own held-out snippet pairs (fit.json).
#: It is guarded beside the correlations because an *untrained* reward net can correlate with the true
#: return by luck (a random MLP's summed output tracks how vigorous the states are, with a random sign;
#: tests/regression_floors.toml records such values), while its held-out pair accuracy stays near chance.
HELDOUT_ACCURACY = "heldout_pair_accuracy"


def heldout_accuracy(fit_report: dict) -> float:
    """Held-out pair accuracy of the learned reward (the ensemble's), from a run's ``fit.json``."""
    training = fit_report.get("training", {})
    value = training.get("ensemble_heldout_acc")
    if value is None and training.get("records"):
        value = training["records"][-1].get("heldout_acc")
    return float("nan") if value is None else float(value)


def measure(task: str, method: str, seed: int, workdir: Path | None = None, overrides: tuple[str, ...] = ()) -> dict[str, float]:
    """Extrapolation metrics (+ held-out pair accuracy) of one fresh run on the committed fixture (production path).

    ``workdir`` gets ``cache/`` (seeded with the fixture) and ``results/``; a
    temporary directory is used (and removed) when it is None. Every call fits
    from scratch: nothing of an earlier run is reused.
    """
    owned = workdir is None
    workdir = Path(tempfile.mkdtemp(prefix="genil-guard-")) if owned else Path(workdir)
    try:
        cache_dir = workdir / "cache"
        seeded_cache(task, cache_dir)
        result = execute(RunSpec(task, method, seed, PRESET, tuple(overrides), demonstrator=DEMONSTRATORS[task]), "extrapolation",
                         results_dir=workdir / "results", cache_dir=cache_dir, quiet=True)
        if "fit" in result.cached_stages:
            raise AssertionError(f"{result.directory} already held a fit; the guard must measure a fresh one")
        rows = result.rows[result.rows["stage"] == "extrapolation"]
        measured = {str(r.metric): float(r.value) for r in rows.itertuples()}
        measured[HELDOUT_ACCURACY] = heldout_accuracy(json.loads((result.directory / "fit.json").read_text()))
        return measured
    finally:
        if owned:
            shutil.rmtree(workdir, ignore_errors=True)


# ----------------------------------------------------------------------------- floors


#: The metrics the guard considers per task. Hopper adds the length-controlled Spearman: there a better
#: policy also survives longer, so plain correlations reward any positive per-step reward (README,
#: "Length confound"); on HalfCheetah every episode lasts 1000 steps and it equals Spearman. Each one
#: gets a floor only where a sabotage proves the floor (:func:`proving_sabotages`); the floors file lists
#: the others under ``[dropped]`` with the values that show why.
GUARDED_METRICS = {
    "halfcheetah": ("spearman", "kendall", HELDOUT_ACCURACY),
    "hopper": ("spearman", "kendall", "partial_spearman_length", HELDOUT_ACCURACY),
}


def learned_reward_methods() -> list[str]:
    """The registry's ranked methods that learn a reward (a ``reward`` config section): the guarded methods."""
    from genil.configuration.registry import method_class, method_names

    return [name for name in method_names() if "reward" in method_class(name).sections]


def guarded_pairs() -> list[tuple[str, str]]:
    """Every (task, method) the guard must cover: each committed fixture x each learned-reward method."""
    return [(task, method) for task in manifest()["fixtures"] for method in learned_reward_methods()]


def load_floors(path: Path = FLOORS) -> dict:
    with open(path, "rb") as handle:
        return tomllib.load(handle)


def floor_entries(floors: dict) -> list[tuple[str, str]]:
    """(task, method) pairs that have floors, in file order."""
    return [(task, method) for task, methods in floors.get("floors", {}).items() for method in methods]


def floor_of(values: list[float], k: float, min_margin: float) -> dict:
    """Floor and spread of one metric over seeds: ``floor = min(mean - margin, lowest value)``, rounded down to 3 decimals.

    ``margin = max(k * sd, min_margin)`` (sample sd, ddof=1) is also the gap a sabotage must open
    below the floor to prove it. The lowest value bounds the floor because with many seeds one can
    lie more than k sd below the mean (up to (n-1)/sqrt(n) sd): a seed that was measured must pass. ``values``: (n_seeds,) the metric at seeds 0..n-1, kept unrounded so
    that the floor can be recomputed exactly from the file.
    """
    array = np.asarray(values, dtype=np.float64)
    mean = float(array.mean())
    sd = float(array.std(ddof=1)) if len(array) > 1 else 0.0
    margin = max(k * sd, min_margin)
    floor = max(-1.0, math.floor(min(mean - margin, float(array.min())) * 1000) / 1000)
    return {"floor": floor, "mean": round(mean, 4), "sd": round(sd, 4), "margin": round(margin, 4),
            "min": round(float(array.min()), 4), "values": [float(v) for v in array]}


def proving_sabotages(fields: dict) -> list[str]:
    """The sabotages whose recorded value lies at least ``margin`` below the floor (NaN never proves)."""
    return [name for name in SABOTAGES
            if fields.get(f"sabotaged_{name}", math.nan) <= fields["floor"] - fields["margin"] + 1e-9]


@dataclass(frozen=True)
class Verdict:
    """The guard's answer for one (task, method): ``failures`` lists each metric below its floor."""

    task: str
    method: str
    measured: dict[str, float]
    floors: dict[str, float]
    failures: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return not self.failures

    def describe(self) -> str:
        parts = [f"{m} {self.measured.get(m, float('nan')):.3f} (floor {f:.3f})" for m, f in self.floors.items()]
        status = "ok" if self.ok else "BELOW FLOOR: " + "; ".join(self.failures)
        return f"{self.task}/{self.method}: " + ", ".join(parts) + f" -> {status}"


def check_floors(task: str, method: str, measured: dict[str, float], floors: dict) -> Verdict:
    """Compare measured extrapolation metrics against the floors file: THE guard check.

    Every metric that has a floor under ``[floors.<task>.<method>]`` is checked. A metric fails when it is below its floor, or missing / not a number
    (NaN compares false, so a broken learner cannot pass by producing NaN).
    """
    entry = floors["floors"][task][method]
    wanted = {metric: float(fields["floor"]) for metric, fields in entry.items()}
    failures = []
    for metric, floor in wanted.items():
        value = measured.get(metric)
        if value is None or not value >= floor:
            failures.append(f"{metric} {value if value is None else round(value, 4)} < floor {floor:.4f}")
    return Verdict(task, method, dict(measured), wanted, tuple(failures))


# ----------------------------------------------------------------------------- sabotage


def _derangement(n: int, rng) -> list[int]:
    """A seeded permutation of range(n) that moves every element (n >= 2)."""
    while True:
        perm = [int(i) for i in rng.permutation(n)]
        if all(p != i for i, p in enumerate(perm)):
            return perm


@contextlib.contextmanager
def shuffled_ranks(seed: int = 0) -> Iterator[None]:
    """Sabotage: every ranked trajectory gets another one's rank before snippet pairs are labelled.

    Wraps the snippet sampler the shared reward learner calls
    (``genil.methods.base.sample_snippet_pairs``), so GenIL, T-REX and D-REX all learn
    from labels that carry no (T-REX: inverted) information. Trajectory i gets
    the constant per-step rank of trajectory ``perm[i]``, a derangement.
    """
    import genil.methods.base
    from genil.core.ranking import RankedSet, RankedTrajectory

    original = genil.methods.base.sample_snippet_pairs

    def sample(ranked, config, rng):
        perm = _derangement(len(ranked.trajectories), np.random.default_rng(seed))
        shuffled = RankedSet(
            pool=ranked.pool,
            trajectories=tuple(
                RankedTrajectory(t.indices, np.full(len(t), ranked.trajectories[p].mean_rank), t.origin)
                for t, p in zip(ranked.trajectories, perm, strict=True)
            ),
        )
        return original(shuffled, config, rng)

    with mock.patch.object(genil.methods.base, "sample_snippet_pairs", sample):
        yield


@contextlib.contextmanager
def zero_learning_rate() -> Iterator[None]:
    """Sabotage: the reward trainer's Adam optimiser runs with learning rate 0.

    ``reward.learning_rate`` must be > 0 by validation, so the optimiser class
    the trainer builds (``torch.optim.Adam``) is replaced by one that forces
    ``lr=0``: every step leaves the weights at their (seeded) initialisation.
    """
    import torch

    class FrozenAdam(torch.optim.Adam):
        def __init__(self, params, lr=0.0, **kwargs):
            super().__init__(params, lr=0.0, **kwargs)

    with mock.patch.object(torch.optim, "Adam", FrozenAdam):
        yield


@contextlib.contextmanager
def flipped_labels() -> Iterator[None]:
    """Sabotage: the training loss reads every pair's label inverted (the better snippet taken as the worse).

    Patches the T-REX loss the reward trainer calls (``genil.core.reward.engine.trex_loss``)
    to score ``1 - labels``: the learner fits the reverse order, while the held-out
    pair accuracy is still scored against the true labels. A sign slip in the loss.
    """
    import genil.core.reward.engine as engine

    original = engine.trex_loss

    def loss(returns, labels):
        return original(returns, 1 - labels)

    with mock.patch.object(engine, "trex_loss", loss):
        yield


SABOTAGES = {"flipped_labels": flipped_labels, "shuffled_ranks": shuffled_ranks, "zero_learning_rate": zero_learning_rate}
