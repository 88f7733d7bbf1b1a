"""``demos archive`` / ``demos restore`` and ``grid --skip-recorded``: resuming a grid without the cache that made its rows."""

from __future__ import annotations

import shutil
from pathlib import Path

import pandas as pd
import pytest

from genil.cli import main
from genil.core.data import DemoSet
from genil.core.tasks import get_task
from genil.demos.training import demos_dir, demos_key
from genil.infra.store import file_sha256
from genil.methods.registry import preset
from genil.runs.grid import GridOptions, expand, run_grid

FIXTURE = Path(__file__).resolve().parent / "data" / "halfcheetah_smoke_demos.npz"
SMOKE = preset("smoke", "halfcheetah")
KEY = demos_key(get_task("halfcheetah"), SMOKE.demos, 0)


def _cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _cache_with(tmp_path: Path, name: str, source: Path = FIXTURE) -> Path:
    """A cache holding ``source`` as smoke HalfCheetah demonstrator 0."""
    directory = demos_dir(tmp_path / name, get_task("halfcheetah"), SMOKE.demos, 0)
    directory.mkdir(parents=True)
    shutil.copy(source, directory / "demos.npz")
    return tmp_path / name


def test_an_archived_demo_set_restores_to_the_same_bytes_under_its_key(tmp_path, capsys):
    cache, results = _cache_with(tmp_path, "cache"), tmp_path / "results"
    code, out, err = _cli(capsys, "demos", "archive", "--task", "halfcheetah", "--demo-seeds", "0", "--preset", "smoke",
                          "--results-dir", str(results), "--cache-dir", str(cache))
    assert code == 0, err
    archived = results / "smoke" / "demo_sets" / "halfcheetah" / f"{KEY}.npz"
    assert out.splitlines()[0] == str(archived) and file_sha256(archived) == file_sha256(FIXTURE)
    elsewhere = tmp_path / "fresh-cache"
    code, out, err = _cli(capsys, "demos", "restore", "--preset", "smoke", "--results-dir", str(results),
                          "--cache-dir", str(elsewhere))
    assert code == 0, err
    restored = demos_dir(elsewhere, get_task("halfcheetah"), SMOKE.demos, 0) / "demos.npz"
    assert file_sha256(restored) == file_sha256(FIXTURE) and "1 of 1 archived demo sets restored" in out
    code, out, _ = _cli(capsys, "demos", "restore", "--preset", "smoke", "--results-dir", str(results),
                        "--cache-dir", str(elsewhere))
    assert code == 0 and "already cached, the same bytes" in out and "0 of 1" in out


def _other_demo_set(tmp_path: Path) -> Path:
    """The fixture with its good demo's rewards changed: the same key, other arrays."""
    import dataclasses

    from genil.core.data import DemoSet

    original = DemoSet.load(FIXTURE)
    good = original.trajectories[original.good]
    changed = dataclasses.replace(good, rewards=good.rewards + 1.0)
    trajectories = tuple(changed if i == original.good else t for i, t in enumerate(original.trajectories))
    other = DemoSet(original.task, trajectories, original.bad, original.good, original.unseen, original.metadata)
    path = tmp_path / "other.npz"
    other.save(path)
    return path


def test_restore_never_replaces_a_different_cached_set_and_archive_never_replaces_an_archived_one(tmp_path, capsys):
    results = tmp_path / "results"
    assert _cli(capsys, "demos", "archive", "--task", "halfcheetah", "--demo-seeds", "0", "--preset", "smoke",
                "--results-dir", str(results), "--cache-dir", str(_cache_with(tmp_path, "cache")))[0] == 0
    other = _other_demo_set(tmp_path)
    retrained = _cache_with(tmp_path, "retrained", other)
    before = file_sha256(demos_dir(retrained, get_task("halfcheetah"), SMOKE.demos, 0) / "demos.npz")
    code, _, err = _cli(capsys, "demos", "restore", "--preset", "smoke", "--results-dir", str(results),
                        "--cache-dir", str(retrained))
    assert code == 2 and "differs from the archived" in err and "move the cache entry aside" in err
    assert file_sha256(demos_dir(retrained, get_task("halfcheetah"), SMOKE.demos, 0) / "demos.npz") == before
    code, _, err = _cli(capsys, "demos", "archive", "--task", "halfcheetah", "--demo-seeds", "0", "--preset", "smoke",
                        "--results-dir", str(results), "--cache-dir", str(retrained))
    assert code == 2 and "holds another demo set" in err
    assert file_sha256(results / "smoke" / "demo_sets" / "halfcheetah" / f"{KEY}.npz") == file_sha256(FIXTURE)


def test_archiving_a_demonstrator_that_is_not_cached_names_the_command(tmp_path, capsys):
    code, _, err = _cli(capsys, "demos", "archive", "--task", "halfcheetah", "--demo-seeds", "4", "--preset", "smoke",
                        "--results-dir", str(tmp_path / "results"), "--cache-dir", str(tmp_path / "empty"))
    assert code == 2 and "python -m genil demos --task halfcheetah --demo-seeds 4" in err
    assert not (tmp_path / "results").exists()


def _archived(tmp_path: Path, capsys) -> Path:
    results = tmp_path / "results"
    assert _cli(capsys, "demos", "archive", "--task", "halfcheetah", "--demo-seeds", "0", "--preset", "smoke",
                "--results-dir", str(results), "--cache-dir", str(_cache_with(tmp_path, "cache")))[0] == 0
    return results


def test_archive_records_the_demonstrator_rows_a_restore_checks_and_refuses_another_set(tmp_path, capsys):
    from genil.demos import demonstrator_table

    results = _archived(tmp_path, capsys)
    rows = demonstrator_table.load(results, "smoke")
    archived = DemoSet.load(FIXTURE)
    assert set(rows["demos_key"]) == {KEY} and len(rows) == 2 + len(archived.unseen), "its demos and unseen set"
    assert demonstrator_table.matches_rows(rows, archived)
    code, _, err = _cli(capsys, "demos", "archive", "--task", "halfcheetah", "--demo-seeds", "0", "--preset", "smoke",
                        "--results-dir", str(results), "--cache-dir",
                        str(_cache_with(tmp_path, "retrained", _other_demo_set(tmp_path))))
    assert code == 2 and "holds another demo set" in err


@pytest.mark.parametrize("damage", ["tampered", "no rows", "unknown task folder"])
def test_restore_checks_every_archived_set_before_it_writes_any(damage, tmp_path, capsys):
    """A set whose trajectories are not those of its demonstrator rows (good-demo rewards changed, key kept), one
    with no rows to check against, or a folder that names no task: one error line, exit 2, nothing cached."""
    results = _archived(tmp_path, capsys)
    archived = results / "smoke" / "demo_sets" / "halfcheetah" / f"{KEY}.npz"
    if damage == "tampered":
        shutil.copy(_other_demo_set(tmp_path), archived)
        expected = "is not the demo set its demonstrator rows recorded"
    elif damage == "no rows":
        for view in results.glob("smoke/demonstrators.*"):  # the table and its views: rows never recorded
            view.unlink()
        expected = "has no demonstrator rows"
    else:
        (results / "smoke" / "demo_sets" / "humanoid").mkdir()
        shutil.copy(archived, results / "smoke" / "demo_sets" / "humanoid" / f"{KEY}.npz")
        expected = "demo_sets/humanoid is not the folder of a task (unknown task 'humanoid'"
    fresh = tmp_path / "fresh"
    code, out, err = _cli(capsys, "demos", "restore", "--preset", "smoke", "--results-dir", str(results),
                          "--cache-dir", str(fresh))
    assert code == 2 and expected in err and len(err.strip().splitlines()) == 1, err
    assert not fresh.exists() or not list(fresh.rglob("*.npz")), "nothing restored"


@pytest.mark.parametrize("where", ["missing folder", "other preset"])
def test_restore_from_where_nothing_is_archived_is_an_error(where, tmp_path, capsys):
    results = _archived(tmp_path, capsys) if where == "other preset" else tmp_path / "nowhere"
    code, _, err = _cli(capsys, "demos", "restore", "--preset", "small", "--results-dir", str(results),
                        "--cache-dir", str(tmp_path / "fresh"))
    assert code == 2 and "small/demo_sets does not exist: no demo sets are archived for preset small" in err


SPECS = dict(tasks=["halfcheetah"], methods=["genil", "trex", "drex", "bc"], seeds=[0, 1], preset="smoke")


@pytest.fixture
def committed(smoke_results, tmp_path, capsys):
    """A copy of the smoke results with their demonstrator rows and archived demo sets, and an empty new cache
    holding only the restored sets: what a fresh clone of a committed grid has."""
    results = tmp_path / "results"
    shutil.copytree(smoke_results.results_dir, results)
    cache = str(smoke_results.cache_dir)
    for argv in (["demos", "--task", "halfcheetah", "--demo-seeds", "0", "1", "--preset", "smoke", "--quiet"],
                 ["demos", "archive", "--task", "halfcheetah", "--demo-seeds", "0", "1", "--preset", "smoke"]):
        assert _cli(capsys, *argv, "--results-dir", str(results), "--cache-dir", cache)[0] == 0
    fresh = tmp_path / "fresh-cache"
    assert _cli(capsys, "demos", "restore", "--preset", "smoke", "--results-dir", str(results),
                "--cache-dir", str(fresh))[0] == 0
    return results, fresh


def test_skip_recorded_runs_only_the_missing_cell_on_a_fresh_cache(committed):
    results, fresh = committed
    runs_path = results / "smoke" / "runs.parquet"
    table = pd.read_parquet(runs_path)
    missing = (table["method"] == "bc") & (table["demonstrator"] == 1)
    assert missing.any()
    pd.DataFrame(table[~missing]).to_parquet(runs_path)
    options = GridOptions(stage="all", results_dir=results, cache_dir=fresh, quiet=True, skip_recorded=True)
    ran = run_grid(expand(**SPECS), options)
    assert [(r.spec.method, r.spec.demonstrator) for r in ran] == [("bc", 1)]
    after = pd.read_parquet(runs_path)
    keys = ["method", "demonstrator", "seed", "trial", "stage", "metric"]
    pd.testing.assert_frame_equal(after[~after["method"].eq("bc") | after["demonstrator"].ne(1)].sort_values(keys)
                                  .reset_index(drop=True), table[~missing].sort_values(keys).reset_index(drop=True))
    assert set(after.loc[(after["method"] == "bc") & (after["demonstrator"] == 1), "stage"]) == {"policy"}
    assert not (fresh / "runs" / "smoke" / "halfcheetah" / "genil").exists(), "recorded cells do not run"
    assert run_grid(expand(**SPECS), options) == [], "now every cell is recorded"


@pytest.mark.slow  # ~12 s; the missing-cell test covers --skip-recorded in the default suite
def test_skip_recorded_runs_a_cell_cut_to_part_of_its_rows_again(committed):
    """A run writes all its rows at once, so a cell left with one policy row (or one PPO model's) was cut by hand:
    it is not recorded, and it runs again."""
    results, fresh = committed
    runs_path = results / "smoke" / "runs.parquet"
    table = pd.read_parquet(runs_path)
    cell = (table["method"] == "genil") & (table["demonstrator"] == 0)
    one_row = cell & (table["stage"] == "policy") & ~((table["trial"] == 0) & (table["metric"] == "return_mean"))
    second_model = (table["method"] == "trex") & (table["demonstrator"] == 1) & (table["trial"] == 1)
    assert one_row.sum() > 1 and second_model.any()
    pd.DataFrame(table[~one_row & ~second_model]).to_parquet(runs_path)
    options = GridOptions(stage="all", results_dir=results, cache_dir=fresh, quiet=True, skip_recorded=True)
    ran = run_grid(expand(**SPECS), options)
    assert sorted((r.spec.method, r.spec.demonstrator) for r in ran) == [("genil", 0), ("trex", 1)]


def test_skip_recorded_refuses_a_demo_set_that_is_not_the_recorded_one(committed, capsys):
    results, fresh = committed
    rows_path = results / "smoke" / "demonstrators.parquet"
    rows = pd.read_parquet(rows_path)
    rows.loc[(rows["demonstrator"] == 1) & (rows["role"] == "good"), "true_return"] += 1.0  # as if retrained elsewhere
    rows.to_parquet(rows_path)
    before = file_sha256(results / "smoke" / "runs.parquet")
    code, _, err = _cli(capsys, "grid", "--tasks", "halfcheetah", "--methods", "genil", "bc", "--seeds", "0", "1",
                        "--preset", "smoke", "--skip-recorded", "--results-dir", str(results), "--cache-dir", str(fresh))
    assert code == 2 and "demonstrator 1 is not the one recorded" in err and "demos restore" in err
    assert file_sha256(results / "smoke" / "runs.parquet") == before
    code, _, err = _cli(capsys, "grid", "--tasks", "halfcheetah", "--methods", "bc", "--seeds", "0", "--preset", "smoke",
                        "--skip-recorded", "--storage", f"sqlite:///{results}/grid.db",
                        "--results-dir", str(results), "--cache-dir", str(fresh))
    assert code == 2 and "--skip-recorded is for a local grid" in err


def test_skip_recorded_needs_demonstrator_rows_to_check_against(smoke_results, tmp_path, capsys):
    results = tmp_path / "results"
    shutil.copytree(smoke_results.results_dir, results)
    (results / "smoke" / "demonstrators.parquet").unlink(missing_ok=True)
    code, _, err = _cli(capsys, "grid", "--tasks", "halfcheetah", "--methods", "bc", "--seeds", "0", "--preset", "smoke",
                        "--skip-recorded", "--results-dir", str(results), "--cache-dir", str(smoke_results.cache_dir))
    assert code == 2 and "no rows for halfcheetah demonstrator 0" in err and "python -m genil demos --task halfcheetah" in err


def test_a_set_larger_than_a_part_is_archived_in_parts_and_restores_to_the_same_bytes(tmp_path, capsys, monkeypatch):
    from genil.demos import archive

    monkeypatch.setattr(archive, "PART_BYTES", 40_000)
    cache, results = _cache_with(tmp_path, "cache"), tmp_path / "results"
    argv = ("demos", "archive", "--task", "halfcheetah", "--demo-seeds", "0", "--preset", "smoke",
            "--results-dir", str(results), "--cache-dir", str(cache))
    code, out, err = _cli(capsys, *argv)
    assert code == 0, err
    folder = results / "smoke" / "demo_sets" / "halfcheetah"
    parts = sorted(folder.iterdir())
    size = FIXTURE.stat().st_size
    assert [p.name for p in parts] == [f"{KEY}.npz.part{i:03d}" for i in range(-(-size // 40_000))]
    assert all(p.stat().st_size <= 40_000 for p in parts) and sum(p.stat().st_size for p in parts) == size
    assert out.splitlines()[:len(parts)] == [str(p) for p in parts]
    assert _cli(capsys, *argv)[:2] == (0, out), "archiving again finds the same parts and writes nothing"
    elsewhere = tmp_path / "fresh-cache"
    code, out, err = _cli(capsys, "demos", "restore", "--preset", "smoke", "--results-dir", str(results),
                          "--cache-dir", str(elsewhere))
    assert code == 0 and "1 of 1 archived demo sets restored" in out, err
    restored = demos_dir(elsewhere, get_task("halfcheetah"), SMOKE.demos, 0) / "demos.npz"
    assert file_sha256(restored) == file_sha256(FIXTURE)


@pytest.mark.parametrize("damage", ["missing", "edited"])
def test_a_set_with_a_missing_or_edited_part_is_not_restored(tmp_path, capsys, monkeypatch, damage):
    from genil.demos import archive

    monkeypatch.setattr(archive, "PART_BYTES", 40_000)
    results = tmp_path / "results"
    assert _cli(capsys, "demos", "archive", "--task", "halfcheetah", "--demo-seeds", "0", "--preset", "smoke",
                "--results-dir", str(results), "--cache-dir", str(_cache_with(tmp_path, "cache")))[0] == 0
    part = results / "smoke" / "demo_sets" / "halfcheetah" / f"{KEY}.npz.part001"
    if damage == "missing":
        part.unlink()
    else:
        data = bytearray(part.read_bytes())
        data[len(data) // 2] ^= 0xFF
        part.write_bytes(bytes(data))
    elsewhere = tmp_path / "fresh-cache"
    code, _, err = _cli(capsys, "demos", "restore", "--preset", "smoke", "--results-dir", str(results),
                        "--cache-dir", str(elsewhere))
    last = -(-FIXTURE.stat().st_size // 40_000) - 1
    expected = f"part 001 of 000-{last:03d} is missing" if damage == "missing" else "(joined from its parts) is truncated"
    assert code != 0 and expected in err and "take the" in err and "/tmp" not in err.split(str(results))[0]
    assert not (elsewhere / "demos").exists(), "nothing is written"
