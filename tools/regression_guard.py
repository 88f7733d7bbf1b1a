"""The extrapolation regression guard: committed demo fixtures, bands, sabotages and the one comparison.

Shared by ``tests/test_regression_guard.py`` (the CI check and its sabotage
tests), ``tests/test_reliability.py`` and ``tools/refresh_floors.py`` (the
command that re-measures the bands).

* Fixtures are named ``<task>_<preset>`` (a second demonstrator of one: ``<task>_<preset>_<seed>``;
  ``tests/data/manifest.json``): demo sets
  written by ``python -m genil demos``, each with its task, preset, demonstrator
  seed, demo cache key, size and sha256. The ``smoke`` ones are quick; the ``small``
  ones are where a method's defining step shows: on ``halfcheetah_small`` GenIL's
  offspring lift its extrapolation above T-REX's, on ``hopper_small`` (an archived
  confirmatory demo set) they lower a length-controlled correlation below T-REX's.
* :func:`seeded_cache` verifies a fixture's checksum and puts it where the
  demo cache expects it, so a run goes through the production path
  (:func:`genil.runs.runner.execute`: cache lookup, method ``fit``, extrapolation
  stage, tidy rows) without training a demonstrator.
* :func:`check_floors` is the guard's comparison; the real test and the
  sabotage tests both call it, so the sabotage tests prove that it can fail.
* :data:`tools.sabotages.SABOTAGES` break one method's defining step each; each band names the
  sabotages that land a margin outside it at every sabotage seed (``proven_by``)
  and those that land outside it by less (``tripped_by``).
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import tempfile
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from genil.core.tasks import get_task
from genil.demos.training import demos_dir, demos_key
from genil.infra.store import file_sha256
from genil.methods.registry import preset
from genil.runs.run_spec import RunSpec
from genil.runs.runner import execute
from tools import sabotages
from tools.sabotages import sabotages_of

ROOT = Path(__file__).resolve().parent.parent
TESTS_DIR = ROOT / "tests"
DATA_DIR = TESTS_DIR / "data"
MANIFEST = DATA_DIR / "manifest.json"
FLOORS = TESTS_DIR / "regression_floors.toml"
REMEASURE = "python tools/refresh_floors.py --write"

#: The margin rule (:func:`band_of`): ``margin = max(SD_MULTIPLIER * sd, MIN_MARGIN)``. Pinned here and in the
#: floors file; tests/test_regression_guard.py fails when the file was measured under another rule.
SD_MULTIPLIER = 3.0
MIN_MARGIN = 0.05


class FixtureError(AssertionError):
    """A committed fixture is missing, altered, or no longer matches the code's demo config."""


def manifest() -> dict:
    return json.loads(MANIFEST.read_text())


def fixture_names() -> list[str]:
    return list(manifest()["fixtures"])


def fixture(name: str) -> dict:
    """The manifest entry of fixture ``name`` (``task``, ``preset``, ``demo_seed``, ``file``, checksums, ...)."""
    entries = manifest()["fixtures"]
    if name not in entries:
        raise FixtureError(f"no committed demo fixture {name!r} in {MANIFEST} (have: {', '.join(entries)})")
    return entries[name]


def fixture_path(name: str) -> Path:
    """The committed demo file of fixture ``name``, after checking its size and sha256 against the manifest."""
    entry = fixture(name)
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


def seeded_cache(name: str, cache_dir: Path) -> Path:
    """Put the verified fixture ``name`` into ``cache_dir``'s demo cache; return the cached file.

    Fails if the fixture's preset demo config now hashes to another key than the one
    the fixture was made under (the fixture would then be served for a config
    that did not make it): regenerate the fixture and refresh the floors.
    """
    source = fixture_path(name)
    entry = fixture(name)
    task, config = get_task(entry["task"]), preset(entry["preset"], entry["task"])
    key = demos_key(task, config.demos, entry["demo_seed"])
    if key != entry["demos_key"]:
        raise FixtureError(
            f"the {entry['preset']} demo config of {task.name} now hashes to {key}, but {source.name} was made under "
            f"{entry['demos_key']}; the demo config or DEMOS_CODE_VERSION changed. Regenerate the fixture "
            f"(tests/data/README.md) and refresh the floors ({REMEASURE})"
        )
    target = demos_dir(cache_dir, task, config.demos, entry["demo_seed"]) / "demos.npz"
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(source, target)
    return target


#: Not an extrapolation metric: the reward learner's accuracy on its own held-out snippet pairs (fit.json).
#: An *untrained* reward net can correlate with the true return by luck (a random MLP's summed output tracks
#: how vigorous the states are, with a random sign), while its held-out pair accuracy stays near chance.
HELDOUT_ACCURACY = "heldout_pair_accuracy"


def heldout_accuracy(fit_report: dict) -> float:
    """Held-out pair accuracy of the learned reward (the ensemble's), from a run's ``fit.json``."""
    training = fit_report.get("training", {})
    value = training.get("ensemble_heldout_acc")
    if value is None and training.get("records"):
        value = training["records"][-1].get("heldout_acc")
    return float("nan") if value is None else float(value)


def measure(name: str, method: str, seed: int, workdir: Path | None = None) -> dict[str, float]:
    """Extrapolation metrics (+ held-out pair accuracy) of one fresh run of ``method`` on fixture ``name``
    (production path, the fixture's preset).

    ``workdir`` gets ``cache/`` (seeded with the fixture) and ``results/``; a temporary directory is used
    (and removed) when it is None. Every call fits from scratch: nothing of an earlier run is reused.
    """
    entry = fixture(name)
    owned = workdir is None
    workdir = Path(tempfile.mkdtemp(prefix="genil-guard-")) if owned else Path(workdir)
    try:
        cache_dir = workdir / "cache"
        seeded_cache(name, cache_dir)
        spec = RunSpec(entry["task"], method, seed, entry["preset"], demonstrator=entry["demo_seed"])
        result = execute(spec, "extrapolation", results_dir=workdir / "results", cache_dir=cache_dir, quiet=True)
        if "fit" in result.cached_stages:
            raise AssertionError(f"{result.directory} already held a fit; the guard must measure a fresh one")
        rows = result.rows[result.rows["stage"] == "extrapolation"]
        measured = {str(r.metric): float(r.value) for r in rows.itertuples()}
        measured[HELDOUT_ACCURACY] = heldout_accuracy(json.loads((result.directory / "fit.json").read_text()))
        return measured
    finally:
        if owned:
            shutil.rmtree(workdir, ignore_errors=True)


# ----------------------------------------------------------------------------- what is guarded

#: What the guard measures: fixture -> method -> the metrics that are candidates for a band (each gets one only
#: where a sabotage proves or trips it); the floors file lists the others under ``[dropped]`` with the values
#: that show why.
#:
#: * ``halfcheetah_small``: every HalfCheetah episode lasts 1000 steps, so plain correlations are length-free;
#:   ``spearman_above_good`` ranks only the unseen trajectories better than the good demo, and
#:   ``frac_above_good_ranked_above`` is the share of them the reward ranks above it (extrapolation proper).
#: * ``hopper_small``: a better Hopper policy also survives longer and counting steps ranks the trajectories
#:   about as well as any reward, so only the two length-controlled correlations count.
#: * ``halfcheetah_smoke``: D-REX's direction. Its smoke reward is stably anti-correlated with the true return
#:   (the smoke-sized BC policy is worse than noise) and inverting its noise order flips the sign. On
#:   ``halfcheetah_small`` a D-REX run (BC, 15 rollouts of 1000 steps) costs ~16 s, too much beside the rest.
#:
#: The smoke fixtures' GenIL and T-REX checks are covered by the small ones, so they are not run twice.
GUARDED = {
    "halfcheetah_small": {method: ("spearman", "kendall", "pearson", "spearman_above_good",
                                   "frac_above_good_ranked_above", HELDOUT_ACCURACY) for method in ("genil", "trex")},
    "hopper_small": {method: ("partial_spearman_length", "spearman_common_length", HELDOUT_ACCURACY)
                     for method in ("genil", "trex", "drex")},
    "halfcheetah_smoke": {"drex": ("spearman", "kendall", HELDOUT_ACCURACY)},
}


def learned_reward_methods() -> list[str]:
    """The registry's ranked methods that learn a reward (a ``reward`` config section): the guarded methods."""
    from genil.methods.registry import method_class, method_names

    return [name for name in method_names() if "reward" in method_class(name).sections]


def guarded_pairs() -> list[tuple[str, str]]:
    """Every (fixture, method) the guard measures, in :data:`GUARDED` order."""
    return [(name, method) for name, methods in GUARDED.items() for method in methods]


def load_floors(path: Path = FLOORS) -> dict:
    with open(path, "rb") as handle:
        return tomllib.load(handle)


def floor_entries(floors: dict) -> list[tuple[str, str]]:
    """(fixture, method) pairs that have bands, in file order."""
    return [(name, method) for name, methods in floors.get("bands", {}).items() for method in methods]


def band_of(values: list[float], k: float = SD_MULTIPLIER, min_margin: float = MIN_MARGIN) -> dict:
    """The band one metric must stay in, from its values over seeds: ``[floor, ceiling]``, 3 decimals, outward.

    ``floor = min(mean - margin, lowest value)``, ``ceiling = max(mean + margin, highest value)``, clipped to
    the metrics' range [-1, 1]; ``margin = max(k * sd, min_margin)`` (sample sd, ddof=1) is also the gap a
    sabotage must open outside the band to prove it. The extreme values bound the band because with many
    seeds one can lie more than k sd from the mean (up to (n-1)/sqrt(n) sd): a seed that was measured must
    pass. The floor says the method still learns what it learned; the ceiling says it still behaves as it
    did (on ``hopper_small`` GenIL's offspring lower a length-controlled correlation below T-REX's, so only
    a ceiling tells GenIL from GenIL without its GA there). ``values``: (n_seeds,) the metric at seeds
    0..n-1, kept unrounded so that the band can be recomputed exactly from the file.
    """
    array = np.asarray(values, dtype=np.float64)
    mean = float(array.mean())
    sd = float(array.std(ddof=1)) if len(array) > 1 else 0.0
    margin = max(k * sd, min_margin)
    floor = max(-1.0, math.floor(min(mean - margin, float(array.min())) * 1000) / 1000)
    ceiling = min(1.0, math.ceil(max(mean + margin, float(array.max())) * 1000) / 1000)
    return {"floor": floor, "ceiling": ceiling, "mean": round(mean, 4), "sd": round(sd, 4), "margin": round(margin, 4),
            "min": round(float(array.min()), 4), "max": round(float(array.max()), 4), "values": [float(v) for v in array]}


def outside_by_margin(value: float | None, fields: dict) -> bool:
    """Whether ``value`` lies at least the margin below the floor or above the ceiling (NaN or missing: always)."""
    if value is None or not math.isfinite(value):
        return True
    return value <= fields["floor"] - fields["margin"] + 1e-9 or value >= fields["ceiling"] + fields["margin"] - 1e-9


def proving_sabotages(method: str, fields: dict) -> list[str]:
    """The sabotages of ``method`` whose recorded values (one per sabotage seed) all lie at least ``margin`` outside
    the band: a proof that holds at several seeds holds at the guard seed on another CPU, which moves a value about
    as a change of seed would."""
    return [name for name in sabotages_of(method)
            if all(outside_by_margin(v, fields) for v in fields.get(f"sabotaged_{name}", [math.nan]))]


def tripping_sabotages(method: str, fields: dict) -> list[str]:
    """The sabotages of ``method`` whose recorded values all lie outside the band but do not prove it (by less than
    the margin at some seed): the guard fails with them, with less room than a proof for another CPU."""
    proven = proving_sabotages(method, fields)
    return [name for name in sabotages_of(method) if name not in proven
            and all(distance_outside(v, fields) > 0 for v in fields.get(f"sabotaged_{name}", [math.nan]))]


def distance_outside(value: float, fields: dict) -> float:
    """How far ``value`` lies outside the band (negative inside it)."""
    return max(fields["floor"] - value, value - fields["ceiling"])


@dataclass(frozen=True)
class Verdict:
    """The guard's answer for one (fixture, method): ``failures`` lists each metric outside its band."""

    fixture: str
    method: str
    measured: dict[str, float]
    bands: dict[str, tuple[float, float]]
    failures: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return not self.failures

    @property
    def tripped(self) -> set[str]:
        return {failure.split()[0] for failure in self.failures}

    def describe(self) -> str:
        parts = [f"{m} {self.measured.get(m, float('nan')):.3f} (band [{lo:.3f}, {hi:.3f}])" for m, (lo, hi) in self.bands.items()]
        status = "ok" if self.ok else "OUTSIDE BAND: " + "; ".join(self.failures)
        return f"{self.fixture}/{self.method}: " + ", ".join(parts) + f" -> {status}"


def check_floors(name: str, method: str, measured: dict[str, float], floors: dict) -> Verdict:
    """Compare measured extrapolation metrics against the floors file: THE guard check.

    Every metric that has a band under ``[bands.<fixture>.<method>]`` is checked. A metric fails when it is
    below its floor, above its ceiling, or missing / not a number (NaN compares false, so a broken learner
    cannot pass by producing NaN).
    """
    entry = floors["bands"][name][method]
    wanted = {metric: (float(fields["floor"]), float(fields["ceiling"])) for metric, fields in entry.items()}
    failures = []
    for metric, (floor, ceiling) in wanted.items():
        value = measured.get(metric)
        if value is None or not floor <= value <= ceiling:
            shown = value if value is None else round(value, 4)
            failures.append(f"{metric} {shown} outside [{floor:.4f}, {ceiling:.4f}]")
    return Verdict(name, method, dict(measured), wanted, tuple(failures))


# ----------------------------------------------------------------------------- sources the floors depend on


def guarded_sources() -> list[str]:
    """The project files a guarded measurement runs (paths relative to the repository root, sorted).

    Every module of ``genil`` and ``baselines`` loaded in this process, plus this file (its sabotages make
    the ``sabotaged_*`` values). Called by the refresh after measuring, when every module a run needs is loaded.
    """
    import sys

    paths = {Path(__file__).resolve(), Path(sabotages.__file__).resolve()}
    for module in list(sys.modules.values()):
        where = getattr(module, "__file__", None)
        if where and Path(where).resolve().is_relative_to(ROOT):
            relative = Path(where).resolve().relative_to(ROOT)
            if relative.parts[0] in ("genil", "baselines"):
                paths.add(Path(where).resolve())
    return sorted(str(path.relative_to(ROOT)) for path in paths)


def sources_hash(sources: list[str]) -> str:
    """sha256 over the listed files' paths and contents (16 hex digits); a missing file hashes as missing."""
    digest = hashlib.sha256()
    for relative in sorted(sources):
        path = ROOT / relative
        digest.update(f"{relative}\0{file_sha256(path) if path.is_file() else 'missing'}\n".encode())
    return digest.hexdigest()[:16]
