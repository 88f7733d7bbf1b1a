"""CI guard on extrapolation quality: every learned-reward method on each guarded demo fixture stays in its bands.

The bands live in ``tests/regression_floors.toml`` (how they were chosen is
written there) and are refreshed only by ``python tools/refresh_floors.py
--write``. The fixtures are ``tests/data/*.npz``, checksummed in
``tests/data/manifest.json``. Every measurement is a fresh run through
:func:`genil.runs.runner.execute` with the fixture pre-seeded in the demo cache.

The sabotage tests break one defining step of a method (GenIL without its
offspring, crossover ranks from the wrong parent, D-REX's noise order inverted,
the loss's labels flipped, ranks shuffled, the learning rate at 0) and assert
that the *same* comparison, :func:`regression_guard.check_floors`, fails on
exactly the bands the floors file says each sabotage proves, each by at least
its margin. The file's bands are recomputed from their recorded seed values
under the pinned margin rule, so a band cannot be loosened or removed
unnoticed, and the floors must have been measured on the code that runs now.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import shutil

import numpy as np
import pytest

from genil.core.data import DemoSet
from genil.core.tasks import get_task
from genil.demos.training import demos_key
from genil.methods.registry import preset
from tools import regression_guard as guard
from tools import sabotages

FLOORS = guard.load_floors()
ENTRIES = guard.floor_entries(FLOORS)
GUARD_SEED = int(FLOORS["guard_seed"])
MAX_FIXTURE_BYTES = 5 * 2**20
MIN_SEEDS = 10
#: The margin rule, pinned: a sabotage must land max(3 sd, 0.05) outside a band set max(3 sd, 0.05) beyond the
#: seeds' mean. A looser rule (a larger margin widens every band) or a weaker proof (a smaller margin) fails here.
PINNED_RULE = {"sd_multiplier": 3.0, "min_margin": 0.05}
CHECKS = [(name, method, sabotage) for name, method in ENTRIES for sabotage in sabotages.sabotages_of(method)
          if sabotage in {s for fields in FLOORS["bands"][name][method].values() for s in fields["proven_by"] + fields["tripped_by"]}]
"""(fixture, method, sabotage) where the floors file says the sabotage trips at least one band."""


def _id(entry):
    return "/".join(entry)


def _metrics(section: str) -> dict[tuple[str, str], dict]:
    return {(f, m): metrics for f, methods in FLOORS.get(section, {}).items() for m, metrics in methods.items()}


def _proven(sabotage: str, key: str = "proven_by") -> set[tuple[str, str, str]]:
    return {(f, m, metric) for (f, m), metrics in _metrics("bands").items()
            for metric, fields in metrics.items() if sabotage in fields[key]}


def test_every_learned_reward_method_is_guarded_on_each_task():
    """Each learned-reward method has bands on a fixture of each task; each guarded metric has a band or a reason."""
    assert set(guard.learned_reward_methods()) == {"genil", "trex", "drex"}
    assert set(guard.GUARDED) <= set(guard.fixture_names())
    covered = {(guard.fixture(name)["task"], method) for name, method in guard.guarded_pairs()}
    assert covered == {(task, method) for task in ("halfcheetah", "hopper") for method in guard.learned_reward_methods()}
    bands, dropped = _metrics("bands"), _metrics("dropped")
    assert set(bands) == set(guard.guarded_pairs()), "every guarded (fixture, method) keeps at least one band"
    assert set(dropped) <= set(bands)
    for (name, method) in bands:
        kept, gone = set(bands[name, method]), set(dropped.get((name, method), {}))
        assert not kept & gone and kept | gone == set(guard.GUARDED[name][method]), (name, method)


def test_the_margin_rule_is_pinned():
    assert {name: FLOORS[name] for name in PINNED_RULE} == PINNED_RULE, (
        f"the floors file was measured under another margin rule; the rule is {PINNED_RULE}")
    assert (guard.SD_MULTIPLIER, guard.MIN_MARGIN) == tuple(PINNED_RULE.values()), "regression_guard's rule was changed"


def test_each_band_is_set_from_its_seeds_and_proven_by_a_sabotage():
    """Recompute every band from its recorded values and every proof from its recorded sabotage values.

    A band removed, edited by hand (loosened) or left without a sabotage that lands a margin outside it fails here.
    """
    assert isinstance(FLOORS["version"], int)
    seeds, sabotage_seeds = FLOORS["measured_seeds"], FLOORS["sabotage_seeds"]
    assert seeds == list(range(len(seeds))) and len(seeds) >= MIN_SEEDS and GUARD_SEED in seeds
    assert GUARD_SEED in sabotage_seeds and len(sabotage_seeds) >= 5, "a proof must hold at several seeds"
    for section in ("bands", "dropped"):
        for (name, method), metrics in _metrics(section).items():
            for metric, fields in metrics.items():
                where = f"{section}.{name}.{method}.{metric}"
                assert len(fields["values"]) == len(seeds), where
                recomputed = guard.band_of(fields["values"], PINNED_RULE["sd_multiplier"], PINNED_RULE["min_margin"])
                assert (fields["floor"], fields["ceiling"]) == (recomputed["floor"], recomputed["ceiling"]), (
                    f"{where}: the band is not [min(mean - margin, lowest seed), max(mean + margin, highest seed)] of its values")
                for key in ("mean", "sd", "margin"):
                    assert fields[key] == pytest.approx(recomputed[key], abs=1e-4), (where, key)
                for sabotage in sabotages.sabotages_of(method):
                    assert len(fields[f"sabotaged_{sabotage}"]) == len(sabotage_seeds), (where, sabotage)
                assert fields["proven_by"] == guard.proving_sabotages(method, fields), where
                assert fields["tripped_by"] == guard.tripping_sabotages(method, fields), where
                if section == "bands":
                    assert fields["proven_by"], f"{where}: no sabotage proves this band"
                    assert fields["floor"] <= min(fields["values"]) and max(fields["values"]) <= fields["ceiling"], where
                else:
                    assert not fields["proven_by"] and fields["reason"], where


def test_every_sabotage_proves_a_band_and_genil_without_offspring_fails_on_both_tasks():
    """Each sabotage proves a band somewhere, but two. ``no_mutation`` moves no guarded metric on these sets
    (docs/ci-guard.md says so). ``no_offspring`` trips GenIL's held-out pair accuracy band on both tasks at every sabotage
    seed, by less than the margin: without offspring the held-out pairs are demo against demo, all ranked right
    (1.0), while GenIL's own include its offspring's (0.95 on HalfCheetah, 0.91 on Hopper); the correlations
    alone cannot tell GenIL from T-REX there (GenIL's seed spread on one demonstrator is too wide)."""
    for sabotage in sabotages.SABOTAGES:
        if sabotage not in ("no_mutation", "no_offspring"):
            assert _proven(sabotage), f"no band is proven by the sabotage {sabotage}"
    caught = _proven("no_offspring") | _proven("no_offspring", "tripped_by")
    tasks = {guard.fixture(name)["task"] for name, method, _ in caught if method == "genil"}
    assert tasks == {"halfcheetah", "hopper"}, f"GenIL without offspring fails the guard on {sorted(tasks)} only"


def test_a_genil_floor_that_trex_falls_below_by_the_margin():
    """On ``halfcheetah_small`` T-REX (the two demos without offspring), averaged over its recorded seeds, lies at
    least GenIL's margin below a GenIL floor: the fixture is one where GenIL's defining step matters."""
    separated = []
    for (name, method), metrics in _metrics("bands").items():
        if method != "genil":
            continue
        trex = {**FLOORS.get("dropped", {}).get(name, {}).get("trex", {}), **FLOORS["bands"].get(name, {}).get("trex", {})}
        for metric, fields in metrics.items():
            if metric in trex and np.mean(trex[metric]["values"]) <= fields["floor"] - fields["margin"]:
                separated.append((name, metric))
    assert ("halfcheetah_small", "frac_above_good_ranked_above") in separated, separated


def test_the_floors_were_measured_on_the_code_that_runs_now():
    sources = FLOORS["measured_sources"]
    for needed in ("genil/core/genetic.py", "genil/methods/genil.py", "baselines/trex.py", "baselines/drex.py",
                   "genil/core/reward/training.py", "genil/core/metrics.py", "tools/regression_guard.py"):
        assert needed in sources, f"{needed} is not among the files the floors were measured on"
    changed = [path for path in sources if not (guard.ROOT / path).is_file()]
    assert guard.sources_hash(sources) == FLOORS["measured_source_sha256"], (
        f"the guarded code changed since the floors were measured ({FLOORS['measured_code_version']})"
        + (f"; gone: {', '.join(changed)}" if changed else "")
        + f". Re-measure them: {guard.REMEASURE} (then commit tests/regression_floors.toml and .md)")


def test_the_floors_table_and_the_docs_table_are_views_of_the_floors_file():
    from tools import refresh_floors

    assert refresh_floors.TABLE.read_text() == refresh_floors.render_table(FLOORS), f"regenerate it: {guard.REMEASURE}"
    page = (guard.ROOT / "docs" / "ci-guard.md").read_text()
    block = re.search(r"<!-- sabotage table -->\n(.*?)\n<!-- end sabotage table -->", page, re.S)
    assert block, "docs/ci-guard.md lacks the sabotage table between its markers"
    assert block.group(1).splitlines() == refresh_floors.sabotage_table(FLOORS), (
        "docs/ci-guard.md's sabotage table is not the floors file's: paste "
        "`python tools/refresh_floors.py --readme-table` between its markers")


@pytest.mark.parametrize("name", guard.fixture_names())
def test_committed_fixture_matches_its_manifest(name):
    path = guard.fixture_path(name)  # checks size and sha256
    entry = guard.fixture(name)
    task = entry["task"]
    # <task>_<preset>, or <task>_<preset>_<demonstrator> for a second demonstrator of one task and preset
    assert path.stat().st_size <= MAX_FIXTURE_BYTES
    assert name in (f"{task}_{entry['preset']}", f"{task}_{entry['preset']}_{entry['demo_seed']}")
    assert entry["command"].startswith(f"python -m genil demos --task {task} --preset {entry['preset']} "
                                       f"--demo-seeds {entry['demo_seed']}")
    assert entry["demos_key"] == demos_key(get_task(task), preset(entry["preset"], task).demos, entry["demo_seed"]), "stale"
    demo_set = DemoSet.load(path)
    demo_set.check_task(task, get_task(task).observation_shape, str(path))
    assert [len(t) for t in demo_set.trajectories] == entry["lengths"]
    assert len(demo_set.unseen) == entry["unseen"] >= 3


def test_an_altered_fixture_is_refused(tmp_path, monkeypatch):
    data = tmp_path / "data"
    shutil.copytree(guard.DATA_DIR, data)
    fixture = data / guard.fixture("halfcheetah_smoke")["file"]
    raw = bytearray(fixture.read_bytes())
    raw[-100] ^= 0xFF
    fixture.write_bytes(bytes(raw))
    monkeypatch.setattr(guard, "DATA_DIR", data)
    with pytest.raises(guard.FixtureError, match="does not match its manifest"):
        guard.seeded_cache("halfcheetah_smoke", tmp_path / "cache")
    assert not (tmp_path / "cache").exists(), "nothing is seeded from an altered fixture"


def test_check_floors_rejects_low_high_missing_and_nan_values():
    floors = {"bands": {"f": {"m": {"spearman": {"floor": 0.5, "ceiling": 0.8}, "kendall": {"floor": 0.4, "ceiling": 1.0}}}}}
    assert guard.check_floors("f", "m", {"spearman": 0.5, "kendall": 1.0}, floors).ok, "a value on its band's edge passes"
    low = guard.check_floors("f", "m", {"spearman": 0.49, "kendall": 0.9}, floors)
    assert not low.ok and low.tripped == {"spearman"}
    assert guard.check_floors("f", "m", {"spearman": 0.81, "kendall": 0.9}, floors).tripped == {"spearman"}
    assert not guard.check_floors("f", "m", {"spearman": math.nan, "kendall": 0.9}, floors).ok
    assert guard.check_floors("f", "m", {"spearman": 0.6}, floors).tripped == {"kendall"}
    assert "OUTSIDE BAND" in low.describe()
    fields = {"floor": 0.5, "ceiling": 0.8, "margin": 0.1}
    assert [guard.outside_by_margin(v, fields) for v in (0.4, 0.41, 0.89, 0.9, math.nan, None)] == [
        True, False, False, True, True, True]


@pytest.mark.parametrize("name,method", ENTRIES, ids=map(_id, ENTRIES))
def test_extrapolation_stays_inside_the_bands(name, method, tmp_path):
    measured = guard.measure(name, method, GUARD_SEED, tmp_path)
    verdict = guard.check_floors(name, method, measured, FLOORS)
    print(verdict.describe())
    assert verdict.ok, verdict.describe() + f"\nIf this change is intended, re-measure with `{guard.REMEASURE}` and commit the new floors."


@pytest.mark.parametrize("name,method,sabotage", CHECKS, ids=map(_id, CHECKS))
def test_each_sabotage_trips_exactly_the_bands_it_proves(name, method, sabotage, tmp_path):
    """The bands this sabotage proves (per the floors file) fail, each at least one margin outside; those it only
    trips fail; no band that its recorded guard-seed value left alone fails by a margin.

    The file records each proving value at least one margin (>= 3 seed sds) outside its band, so a rerun on
    another CPU, which moves it by far less, still trips.
    """
    bands = FLOORS["bands"][name][method]
    must_trip = {metric for metric, fields in bands.items() if sabotage in fields["proven_by"]}
    with sabotages.SABOTAGES[sabotage].make():
        measured = guard.measure(name, method, GUARD_SEED, tmp_path)
    verdict = guard.check_floors(name, method, measured, FLOORS)
    print(verdict.describe())
    tripped_only = {metric for metric, fields in bands.items() if sabotage in fields["tripped_by"]}
    at_guard_seed = FLOORS["sabotage_seeds"].index(GUARD_SEED)
    recorded_outside = {metric for metric, fields in bands.items()
                        if guard.distance_outside(fields[f"sabotaged_{sabotage}"][at_guard_seed], fields) > 0}
    by_margin = {metric for metric, fields in bands.items() if guard.outside_by_margin(measured.get(metric), fields)}
    assert must_trip | tripped_only <= verdict.tripped, (
        f"the guard passed {sorted((must_trip | tripped_only) - verdict.tripped)} with {sabotage}: {verdict.describe()}")
    assert must_trip <= by_margin <= must_trip | recorded_outside, (
        f"{sabotage} should put {sorted(must_trip)} a margin outside their bands, and no band it left at seed "
        f"{GUARD_SEED} when measured ({sorted(recorded_outside)}) may be added; got {sorted(by_margin)}: " + verdict.describe())


def test_the_genetic_and_noise_sabotages_do_what_they_say():
    """Checked on the functions they patch: GenIL's breed, the GA's crossover, D-REX's ranked set."""
    import baselines.drex
    import genil.core.genetic as genetic
    import genil.methods.genil as genil_method
    from genil.core.genetic import GeneticConfig, initial_ranked_set

    config = GeneticConfig(n_offspring=4, n_ranks=4, crossover_step=5, p_mutation=0.3)
    demos = initial_ranked_set(np.zeros((40, 3)), np.ones((40, 3)), config)
    with sabotages.SABOTAGES["no_offspring"].make():
        assert len(genil_method.breed(demos, config, np.random.default_rng(0))[0].trajectories) == 2
    assert len(genil_method.breed(demos, config, np.random.default_rng(0))[0].trajectories) == 6
    bad, good = demos.trajectories
    with sabotages.SABOTAGES["wrong_parent_ranks"].make():
        child = genetic.crossover_and_mutate(bad, good, len(demos.pool), config, np.random.default_rng(1))
    from_bad = (child["indices"] < 40) & ~child["mutated"]
    assert from_bad.any() and (~from_bad & ~child["mutated"]).any()
    assert np.all(child["ranks"][from_bad] == 4.0) and np.all(child["ranks"][~from_bad & ~child["mutated"]] == 0.0)
    with sabotages.SABOTAGES["no_mutation"].make():
        child = genetic.crossover_and_mutate(bad, good, len(demos.pool), dataclasses.replace(config, p_mutation=1.0),
                                             np.random.default_rng(1))
    assert not child["mutated"].any()
    with sabotages.SABOTAGES["inverted_noise_order"].make():
        ranked = baselines.drex.RankedSet.from_observations([np.zeros((5, 3))] * 3, [0.0, 1.0, 2.0])
    assert [t.mean_rank for t in ranked.trajectories] == [2.0, 1.0, 0.0]


def test_the_learner_sabotages_do_what_they_say(tmp_path):
    """Zero learning rate: the loss never moves; shuffled ranks: T-REX learns the inverted order; flipped labels:
    the inverted order is learned while the held-out pairs are still scored against the true labels."""
    with sabotages.SABOTAGES["zero_learning_rate"].make():
        guard.measure("hopper_small", "trex", GUARD_SEED, tmp_path / "frozen")
    frozen = json.loads(next((tmp_path / "frozen").rglob("fit.json")).read_text())["training"]["records"]
    assert len(frozen) >= 2 and np.allclose([r["loss"] for r in frozen], frozen[0]["loss"], rtol=1e-5)
    with sabotages.SABOTAGES["shuffled_ranks"].make():
        inverted = guard.measure("hopper_small", "trex", GUARD_SEED, tmp_path / "shuffled")
    assert inverted["partial_spearman_length"] < 0, "with two trajectories a derangement swaps them"
    assert inverted[guard.HELDOUT_ACCURACY] > 0.5, "shuffled ranks also shuffle the held-out labels"
    with sabotages.SABOTAGES["flipped_labels"].make():
        flipped = guard.measure("hopper_small", "trex", GUARD_SEED, tmp_path / "flipped")
    assert flipped["partial_spearman_length"] < 0 and flipped[guard.HELDOUT_ACCURACY] < 0.5
