"""CI guard on extrapolation quality: every learned-reward method on each committed demo fixture stays above its floors.

The floors live in ``tests/regression_floors.toml`` (how they were chosen is
written there) and are refreshed only by ``python tests/refresh_floors.py
--write``. The fixtures are ``tests/data/*_smoke_demos.npz``, checksummed in
``tests/data/manifest.json``. Every measurement is a fresh run through
:func:`genil.pipeline.runner.execute` with the fixture pre-seeded in the demo cache.

The sabotage tests break the learner (loss labels flipped; ranks shuffled
among the ranked trajectories; reward optimiser learning rate forced to 0) and
assert that the *same* comparison, :func:`regression_guard.check_floors`,
fails on exactly the floors the floors file says each sabotage proves, by the
recorded margin. The file's floors are recomputed from their recorded seed
values, so a floor cannot be loosened or removed unnoticed.
"""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import regression_guard as guard

from genil.configuration.config import preset
from genil.core.data import DemoSet
from genil.core.tasks import get_task
from genil.pipeline.demos import demos_key

FLOORS = guard.load_floors()
ENTRIES = guard.floor_entries(FLOORS)
GUARD_SEED = int(FLOORS["guard_seed"])
MAX_FIXTURE_BYTES = 5 * 2**20
MIN_SEEDS = 10
PROOFS = [(task, method, name) for task, method in ENTRIES for name in guard.SABOTAGES
          if any(name in fields["proven_by"] for fields in FLOORS["floors"][task][method].values())]
"""(task, method, sabotage) where the floors file says the sabotage trips at least one floor."""


def _id(entry):
    return "/".join(entry)


def _metrics(section: str) -> dict[tuple[str, str], dict]:
    return {(t, m): metrics for t, methods in FLOORS.get(section, {}).items() for m, metrics in methods.items()}


def test_every_fixture_and_learned_reward_method_is_guarded():
    """The guarded set equals fixtures x learned-reward methods, and each metric has a floor or a recorded reason."""
    assert set(guard.learned_reward_methods()) == {"genil", "trex", "drex"}
    assert set(guard.manifest()["fixtures"]) == set(guard.GUARDED_METRICS) == {"halfcheetah", "hopper"}
    floors, dropped = _metrics("floors"), _metrics("dropped")
    assert set(floors) == set(guard.guarded_pairs()), "every (task, method) keeps at least one floor"
    assert set(dropped) <= set(floors)
    for pair in floors:
        kept, gone = set(floors[pair]), set(dropped.get(pair, {}))
        assert not kept & gone and kept | gone == set(guard.GUARDED_METRICS[pair[0]]), pair


def test_each_floor_is_set_from_its_seeds_and_proven_by_a_sabotage():
    """Recompute every floor from its recorded values and every proof from its recorded sabotage values.

    A floor removed, edited by hand (loosened) or left without a sabotage that lands a margin below it fails here.
    """
    assert isinstance(FLOORS["version"], int) and FLOORS["preset"] == guard.PRESET
    assert FLOORS["sd_multiplier"] >= 2, "k < 2 could put the guard seed itself below its floor"
    seeds = FLOORS["measured_seeds"]
    assert seeds == list(range(len(seeds))) and len(seeds) >= MIN_SEEDS and GUARD_SEED in seeds
    for section in ("floors", "dropped"):
        for (task, method), metrics in _metrics(section).items():
            for metric, fields in metrics.items():
                where = f"{section}.{task}.{method}.{metric}"
                assert len(fields["values"]) == len(seeds), where
                recomputed = guard.floor_of(fields["values"], FLOORS["sd_multiplier"], FLOORS["min_margin"])
                assert fields["floor"] == recomputed["floor"], f"{where}: floor is not min(mean - margin, lowest seed) of its values"
                for name in ("mean", "sd", "margin"):
                    assert fields[name] == pytest.approx(recomputed[name], abs=1e-4), (where, name)
                assert {f"sabotaged_{name}" for name in guard.SABOTAGES} <= set(fields), where
                assert fields["proven_by"] == guard.proving_sabotages(fields), where
                if section == "floors":
                    assert fields["proven_by"], f"{where}: no sabotage proves this floor"
                    assert fields["floor"] <= min(fields["values"]), f"{where}: a measured seed is below its own floor"
                else:
                    assert not fields["proven_by"] and fields["reason"], where


def test_the_floors_table_is_the_view_of_the_floors_file():
    import refresh_floors

    table = refresh_floors.TABLE.read_text()
    assert table == refresh_floors.render_table(FLOORS), "regenerate it: python tests/refresh_floors.py --write"
    proofs = [row for row in table.splitlines() if row.count("|") == 13 and row.split("|")[9].strip() in guard.SABOTAGES]
    assert len(proofs) == sum(len(f["proven_by"]) for metrics in _metrics("floors").values() for f in metrics.values())


@pytest.mark.parametrize("task", sorted(guard.manifest()["fixtures"]))
def test_committed_fixture_matches_its_manifest(task):
    path = guard.fixture_path(task)  # checks size and sha256
    entry = guard.manifest()["fixtures"][task]
    assert path.stat().st_size <= MAX_FIXTURE_BYTES
    assert entry["command"].startswith(f"python -m genil demos --task {task} --preset {guard.PRESET}")
    assert entry["demos_key"] == demos_key(get_task(task), preset(guard.PRESET, task).demos, guard.DEMONSTRATORS[task]), "fixture is stale"
    demo_set = DemoSet.load(path)
    demo_set.check_task(task, get_task(task).observation_shape, str(path))
    assert [len(t) for t in demo_set.trajectories] == entry["lengths"]
    assert len(demo_set.unseen) == entry["unseen"] >= 3


def test_an_altered_fixture_is_refused(tmp_path, monkeypatch):
    data = tmp_path / "data"
    shutil.copytree(guard.DATA_DIR, data)
    fixture = data / guard.manifest()["fixtures"]["halfcheetah"]["file"]
    raw = bytearray(fixture.read_bytes())
    raw[-100] ^= 0xFF
    fixture.write_bytes(bytes(raw))
    monkeypatch.setattr(guard, "DATA_DIR", data)
    with pytest.raises(guard.FixtureError, match="does not match its manifest"):
        guard.seeded_cache("halfcheetah", tmp_path / "cache")
    assert not (tmp_path / "cache").exists(), "nothing is seeded from an altered fixture"


def test_check_floors_rejects_low_missing_and_nan_values():
    floors = {"floors": {"t": {"m": {"spearman": {"floor": 0.5}, "kendall": {"floor": 0.4}}}}}
    assert guard.check_floors("t", "m", {"spearman": 0.5, "kendall": 0.9}, floors).ok, "a value at its floor passes"
    low = guard.check_floors("t", "m", {"spearman": 0.49, "kendall": 0.9}, floors)
    assert not low.ok and low.failures[0].startswith("spearman")
    assert not guard.check_floors("t", "m", {"spearman": math.nan, "kendall": 0.9}, floors).ok
    assert not guard.check_floors("t", "m", {"spearman": 0.9}, floors).ok
    assert "BELOW FLOOR" in low.describe()


@pytest.mark.parametrize("task,method", ENTRIES, ids=map(_id, ENTRIES))
def test_extrapolation_stays_above_the_floors(task, method, tmp_path):
    measured = guard.measure(task, method, GUARD_SEED, tmp_path)
    verdict = guard.check_floors(task, method, measured, FLOORS)
    print(verdict.describe())
    assert verdict.ok, verdict.describe() + (
        "\nIf this drop is intended, re-measure with `python tests/refresh_floors.py` and commit the new floors."
    )


@pytest.mark.parametrize("task,method,sabotage", PROOFS, ids=map(_id, PROOFS))
def test_each_sabotage_trips_the_floors_it_proves(task, method, sabotage, tmp_path):
    """Exactly the metrics whose floors this sabotage proves (per the floors file) must fail.

    The file records each proving value at least one margin (>= k seed sds) below its floor, so a rerun on
    another CPU, which moves it by far less, still trips.
    """
    floors = FLOORS["floors"][task][method]
    must_trip = {metric for metric, fields in floors.items() if sabotage in fields["proven_by"]}
    with guard.SABOTAGES[sabotage]():
        measured = guard.measure(task, method, GUARD_SEED, tmp_path)
    verdict = guard.check_floors(task, method, measured, FLOORS)
    print(verdict.describe())
    tripped = {failure.split()[0] for failure in verdict.failures}
    assert must_trip <= tripped, f"the guard passed {sorted(must_trip - tripped)} with {sabotage}: {verdict.describe()}"


def test_sabotages_do_what_they_say(tmp_path):
    """Zero learning rate: the loss never moves; shuffled ranks: T-REX learns the inverted order; flipped labels:
    the inverted order is learned while the held-out pairs are still scored against the true labels."""
    with guard.zero_learning_rate():
        guard.measure("halfcheetah", "trex", GUARD_SEED, tmp_path / "frozen")
    frozen = json.loads(next((tmp_path / "frozen").rglob("fit.json")).read_text())["training"]["records"]
    assert len(frozen) >= 2 and np.allclose([r["loss"] for r in frozen], frozen[0]["loss"], rtol=1e-5)
    with guard.shuffled_ranks():
        inverted = guard.measure("halfcheetah", "trex", GUARD_SEED, tmp_path / "shuffled")
    assert inverted["spearman"] < 0, "with two trajectories a derangement swaps them: the order is learned upside down"
    with guard.flipped_labels():
        flipped = guard.measure("halfcheetah", "trex", GUARD_SEED, tmp_path / "flipped")
    assert flipped["spearman"] < 0 and flipped[guard.HELDOUT_ACCURACY] < 0.5
    assert inverted[guard.HELDOUT_ACCURACY] > 0.5, "shuffled ranks also shuffle the held-out labels"
