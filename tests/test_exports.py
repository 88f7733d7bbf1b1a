"""``demos export``: a cached demo set written in the import format, and imported back to the same arrays."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from genil.cli import main
from genil.core.data import DemoSet
from genil.core.tasks import get_task
from genil.demos.importers import load_imported_demos
from genil.demos.training import demos_dir
from genil.methods.registry import preset

FIXTURE = Path(__file__).resolve().parent / "data" / "halfcheetah_smoke_demos.npz"


@pytest.fixture
def cache(tmp_path) -> Path:
    """A cache holding the committed HalfCheetah demo set as smoke demonstrator 0 (what `genil demos` caches)."""
    directory = demos_dir(tmp_path / "cache", get_task("halfcheetah"), preset("smoke", "halfcheetah").demos, 0)
    directory.mkdir(parents=True)
    shutil.copy(FIXTURE, directory / "demos.npz")
    return tmp_path / "cache"


def _cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_an_exported_demo_set_imports_back_to_identical_arrays(cache, tmp_path, capsys):
    folder = tmp_path / "shared"
    code, out, err = _cli(capsys, "demos", "export", "--task", "halfcheetah", "--demo-seed", "0", "--preset", "smoke",
                          "--to", str(folder), "--cache-dir", str(cache))
    assert code == 0, err
    assert out.splitlines()[0] == str(folder) and "demos import --task halfcheetah" in out
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["task"] == "halfcheetah" and "demonstrator 0 of preset smoke" in manifest["description"]
    assert "CPU / torch / device: unrecorded" in manifest["description"], "the fixture predates the hardware record"
    assert sorted(p.name for p in folder.iterdir()) == sorted([e["file"] for e in manifest["episodes"]] + ["manifest.json"])
    code, _, err = _cli(capsys, "demos", "import", "--task", "halfcheetah", "--from", str(folder), "--name", "shared",
                        "--cache-dir", str(tmp_path / "elsewhere"))
    assert code == 0, err
    original, imported = DemoSet.load(FIXTURE), load_imported_demos(tmp_path / "elsewhere", "halfcheetah", "shared")
    assert (imported.bad, imported.good, imported.unseen) == (original.bad, original.good, original.unseen)
    for ours, theirs in zip(original.trajectories, imported.trajectories, strict=True):
        for name in ("observations", "actions", "rewards"):
            a, b = getattr(ours, name), getattr(theirs, name)
            assert a.dtype == b.dtype and np.array_equal(a, b), name  # a copy of the stored arrays: bit for bit
        assert (ours.checkpoint, ours.episode, ours.terminated) == (theirs.checkpoint, theirs.episode, theirs.terminated)


def test_exporting_a_demonstrator_that_is_not_cached_is_one_error_line(tmp_path, capsys):
    code, _, err = _cli(capsys, "demos", "export", "--task", "halfcheetah", "--demo-seed", "3", "--preset", "smoke",
                        "--to", str(tmp_path / "out"), "--cache-dir", str(tmp_path / "cache"))
    assert code == 2 and err.startswith("error: ") and err.count("\n") == 1
    assert "not in the cache" in err and "python -m genil demos --task halfcheetah --demo-seeds 3 --preset smoke" in err
    assert not (tmp_path / "out").exists()


def test_export_never_writes_into_a_folder_that_holds_files(cache, tmp_path, capsys):
    folder = tmp_path / "taken"
    folder.mkdir()
    (folder / "mine.txt").write_text("keep")
    code, _, err = _cli(capsys, "demos", "export", "--task", "halfcheetah", "--preset", "smoke", "--to", str(folder),
                        "--cache-dir", str(cache))
    assert code == 2 and "not an empty folder" in err
    assert [p.name for p in folder.iterdir()] == ["mine.txt"] and [p.name for p in tmp_path.iterdir()
                                                                  if p.name.startswith(".")] == []
