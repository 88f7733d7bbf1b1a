"""Demos from outside: npz folders and Minari datasets imported, validated, stored, and run on."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from genil.cli import main
from genil.core.data import DemoSet
from genil.demos.importers import imported_dir, load_imported_demos
from genil.demos.training import summarise
from genil.infra.errors import DataError
from genil.infra.results import load_points
from genil.infra.store import file_sha256
from genil.runs.run_spec import RunSpec, resolve_run

FIXTURE = Path(__file__).resolve().parent / "data" / "halfcheetah_smoke_demos.npz"
MINARI_ID = "genil-test/halfcheetah-random-v0"


@pytest.fixture(scope="module")
def fixture_set() -> DemoSet:
    return DemoSet.load(FIXTURE)


def write_folder(folder: Path, demo_set: DemoSet, n_unseen: int | None = None) -> Path:
    """One .npz per trajectory of ``demo_set`` (bad, good, then unseen) and a manifest naming roles and checkpoints."""
    folder.mkdir(parents=True)
    roles = [("bad", demo_set.bad), ("good", demo_set.good)] + [("unseen", i) for i in demo_set.unseen[:n_unseen]]
    entries = []
    for role, index in roles:
        t = demo_set.trajectories[index]
        name = f"ck{t.checkpoint}_ep{t.episode}.npz"
        np.savez(folder / name, observations=t.observations, actions=t.actions, rewards=t.rewards)
        entries.append({"file": name, "role": role, "checkpoint": t.checkpoint, "episode": t.episode})
    (folder / "manifest.json").write_text(json.dumps({"task": demo_set.task, "episodes": entries}))
    return folder


def import_cli(capsys, task: str, source, name: str, cache: Path, *extra: str) -> tuple[int, str, str]:
    code = main(["demos", "import", "--task", task, "--from", str(source), "--name", name, "--cache-dir", str(cache), *extra])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def snapshot(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): file_sha256(p) for p in sorted(root.rglob("*")) if p.is_file()}


def test_npz_folder_import_stores_the_demo_format(tmp_path, capsys, fixture_set):
    folder = write_folder(tmp_path / "episodes", fixture_set)
    code, out, err = import_cli(capsys, "halfcheetah", folder, "mine", tmp_path / "cache")
    assert code == 0, err
    path = tmp_path / "cache" / "demos" / "halfcheetah" / "imported" / "mine" / "demos.npz"
    assert out.splitlines()[0] == str(path)
    stored = DemoSet.load(path)  # the ordinary demo format
    loaded = load_imported_demos(tmp_path / "cache", "halfcheetah", "mine")
    assert loaded.metadata["sha256"] == file_sha256(path)
    assert loaded.metadata["imported"]["name"] == "mine" and loaded.metadata["imported"]["kind"] == "npz"
    assert (stored.bad, stored.good, len(stored.unseen)) == (0, 1, len(fixture_set.unseen))
    for ours, theirs in zip(stored.trajectories, fixture_set.trajectories, strict=True):
        np.testing.assert_array_equal(ours.observations, theirs.observations)
        np.testing.assert_array_equal(ours.actions, theirs.actions)
        np.testing.assert_array_equal(ours.rewards, theirs.rewards)
        assert (ours.checkpoint, ours.episode) == (theirs.checkpoint, theirs.episode)
    assert json.loads((path.parent / "summary.json").read_text()) == json.loads(json.dumps(summarise(stored)))


def test_unknown_imported_name_lists_the_imported_ones(tmp_path, capsys, fixture_set):
    cache = tmp_path / "cache"
    assert import_cli(capsys, "halfcheetah", write_folder(tmp_path / "f", fixture_set, 3), "mine", cache)[0] == 0
    with pytest.raises(DataError, match=r"no imported demo set 'other' .*imported sets of halfcheetah: mine"):
        load_imported_demos(cache, "halfcheetah", "other")
    code = main(["run", "--task", "halfcheetah", "--method", "trex", "--demos", "other", "--cache-dir", str(cache),
                 "--results-dir", str(tmp_path / "results"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "imported sets of halfcheetah: mine" in err
    with pytest.raises(DataError, match="is not allowed"):
        load_imported_demos(cache, "halfcheetah", "../imported/mine")


def _rewrite(folder: Path, file: str, **changes) -> None:
    with np.load(folder / file) as archive:
        arrays = {k: archive[k] for k in archive.files}
    arrays.update(changes)
    np.savez(folder / file, **{k: v for k, v in arrays.items() if v is not None})


def _edit_manifest(folder: Path, edit) -> None:
    manifest = json.loads((folder / "manifest.json").read_text())
    edit(manifest["episodes"])
    (folder / "manifest.json").write_text(json.dumps(manifest))


def _nan_observation(folder: Path) -> None:
    with np.load(folder / "ck8_ep0.npz") as archive:
        observations = archive["observations"].copy()
    observations[5, 3] = np.nan
    _rewrite(folder, "ck8_ep0.npz", observations=observations)


def _huge_observation(folder: Path) -> None:
    with np.load(folder / "ck8_ep0.npz") as archive:
        observations = archive["observations"].astype(np.float64)
    observations[7, 0] = 1e300  # finite, but no float32
    _rewrite(folder, "ck8_ep0.npz", observations=observations)


def _short_actions(folder: Path) -> None:
    with np.load(folder / "ck36_ep0.npz") as archive:
        _rewrite(folder, "ck36_ep0.npz", actions=archive["actions"][:-1])


def _narrow_actions(folder: Path) -> None:
    with np.load(folder / "ck36_ep0.npz") as archive:
        _rewrite(folder, "ck36_ep0.npz", actions=archive["actions"][:, :5])


def _swap_roles(entries: list) -> None:
    entries[0]["role"], entries[1]["role"] = "good", "bad"


def _two_unseen(folder: Path) -> None:
    manifest = json.loads((folder / "manifest.json").read_text())
    for entry in manifest["episodes"][4:]:
        (folder / entry["file"]).unlink()
    (folder / "manifest.json").write_text(json.dumps({**manifest, "episodes": manifest["episodes"][:4]}))


def _drop_task(folder: Path) -> None:
    manifest = json.loads((folder / "manifest.json").read_text())
    (folder / "manifest.json").write_text(json.dumps({"episodes": manifest["episodes"]}))


MALFORMED = {
    "missing manifest": (lambda f: (f / "manifest.json").unlink(), "halfcheetah", "has no manifest.json"),
    "mismatched shapes": (_short_actions, "halfcheetah", "has 1000 observations, 999 actions and 1000 rewards"),
    "NaN observation": (_nan_observation, "halfcheetah", "ck8_ep0.npz has a NaN or infinite observation at step 5"),
    "observation beyond float32": (lambda f: _huge_observation(f), "halfcheetah",
                                   "ck8_ep0.npz has an observation at step 7 beyond float32's range"),
    "wrong task": (lambda f: None, "hopper", "says its episodes are of task 'halfcheetah', not 'hopper'"),
    "wrong task, no task in the manifest": (_drop_task, "hopper",
                                            "has observations of shape (17,), but task 'hopper' (Hopper-v5) produces (11,)"),
    "wrong action shape": (_narrow_actions, "halfcheetah", "has actions of shape (5,), but task 'halfcheetah' takes (6,)"),
    "missing key": (lambda f: _rewrite(f, "ck8_ep0.npz", rewards=None), "halfcheetah", "has no ['rewards']"),
    "bad not below good": (lambda f: _edit_manifest(f, _swap_roles), "halfcheetah", "swap their roles"),
    "too few unseen": (_two_unseen, "halfcheetah", "got 1 bad, 1 good, 2 unseen"),
    "unknown role": (lambda f: _edit_manifest(f, lambda e: e[2].update(role="ok")), "halfcheetah", "role 'ok' is not one of"),
    "unlisted file": (lambda f: np.savez(f / "extra.npz", observations=np.zeros((3, 17))), "halfcheetah",
                      "['extra.npz'] that manifest.json does not list"),
    "corrupt file": (lambda f: (f / "ck8_ep0.npz").write_bytes(b"not a zip"), "halfcheetah", "cannot be read as an .npz"),
}


@pytest.mark.parametrize("case", list(MALFORMED))
def test_malformed_import_is_one_error_line_and_changes_nothing(tmp_path, capsys, fixture_set, case):
    cache = tmp_path / "cache"
    assert import_cli(capsys, "halfcheetah", write_folder(tmp_path / "good", fixture_set, 4), "mine", cache)[0] == 0
    assert import_cli(capsys, "hopper", write_folder(tmp_path / "hopper", DemoSet.load(FIXTURE.with_name("hopper_smoke_demos.npz")), 3),
                      "mine", cache)[0] == 0
    before = snapshot(cache)
    mutate, task, message = MALFORMED[case]
    folder = write_folder(tmp_path / "bad", fixture_set, 4)
    mutate(folder)
    code, out, err = import_cli(capsys, task, folder, "mine", cache, "--replace")
    assert code == 2 and out == ""
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err
    assert message in err
    assert snapshot(cache) == before


def test_an_existing_name_is_kept_without_replace(tmp_path, capsys, fixture_set):
    cache = tmp_path / "cache"
    assert import_cli(capsys, "halfcheetah", write_folder(tmp_path / "a", fixture_set, 3), "mine", cache)[0] == 0
    before = snapshot(cache)
    code, _, err = import_cli(capsys, "halfcheetah", write_folder(tmp_path / "b", fixture_set, 5), "mine", cache)
    assert code == 2 and "already exists" in err and "--replace" in err
    assert snapshot(cache) == before
    assert import_cli(capsys, "halfcheetah", tmp_path / "b", "mine", cache, "--replace")[0] == 0
    assert len(load_imported_demos(cache, "halfcheetah", "mine").unseen) == 5


def _collect_minari_dataset(n_episodes: int = 5, steps: int = 40) -> None:
    """A random-policy HalfCheetah-v5 dataset made with Minari's DataCollector in $MINARI_DATASETS_PATH."""
    import gymnasium as gym
    import minari

    env = minari.DataCollector(gym.make("HalfCheetah-v5", max_episode_steps=steps))
    env.action_space.seed(0)
    for episode in range(n_episodes):
        env.reset(seed=episode)
        done = False
        while not done:
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            done = terminated or truncated
    env.create_dataset(dataset_id=MINARI_ID, algorithm_name="random", author="genil-bench tests",
                       author_email="tests@example.org", code_permalink="tests/test_imports.py",
                       description="random HalfCheetah-v5 actions", eval_env="HalfCheetah-v5")
    env.close()


def test_minari_dataset_import(tmp_path, capsys, monkeypatch):
    import minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    _collect_minari_dataset()
    episodes = {int(e.id): e for e in minari.load_dataset(MINARI_ID).iterate_episodes()}
    by_return = sorted(episodes, key=lambda i: episodes[i].rewards.sum())
    low, high = by_return[0], by_return[-1]
    cache, source = tmp_path / "cache", f"minari:{MINARI_ID}"

    code, _, err = import_cli(capsys, "halfcheetah", source, "random", cache)
    assert code == 2 and "--bad-episode ID --good-episode ID" in err and f"lowest first: {low}: " in err
    refused = {
        "swapped demos": ("halfcheetah", ["--bad-episode", str(high), "--good-episode", str(low)], "swap their roles"),
        "wrong task": ("hopper", ["--bad-episode", str(low), "--good-episode", str(high)], "recorded on HalfCheetah-v5"),
        "no such episode": ("halfcheetah", ["--bad-episode", "99", "--good-episode", str(high)], "has no episode 99"),
    }
    for task, flags, message in refused.values():
        code, _, err = import_cli(capsys, task, source, "random", cache, *flags)
        assert code == 2 and message in err and err.count("\n") == 1
    code, _, err = import_cli(capsys, "halfcheetah", "minari:genil-test/absent-v0", "random", cache)
    assert code == 2 and "not in the local Minari data path" in err
    assert not cache.exists() or not any(cache.rglob("*.npz"))

    code, _, err = import_cli(capsys, "halfcheetah", source, "random", cache, "--bad-episode", str(low), "--good-episode", str(high))
    assert code == 0, err
    stored = load_imported_demos(cache, "halfcheetah", "random")
    assert stored.metadata["imported"]["source"] == source
    assert [t.episode for t in stored.trajectories] == [low, high, *[i for i in sorted(episodes) if i not in (low, high)]]
    for t in stored.trajectories:
        episode = episodes[t.episode]
        assert len(t) == len(episode.actions) == 40
        np.testing.assert_array_equal(t.observations, episode.observations[:-1].astype(np.float32))
        np.testing.assert_array_equal(t.actions, episode.actions)
        np.testing.assert_array_equal(t.rewards, episode.rewards)


def test_run_and_grid_learn_from_the_imported_set(tmp_path, capsys, fixture_set):
    cache, results = tmp_path / "cache", tmp_path / "results"
    assert import_cli(capsys, "halfcheetah", write_folder(tmp_path / "f", fixture_set), "mine", cache)[0] == 0
    common = ["--preset", "smoke", "--stage", "extrapolation", "--cache-dir", str(cache), "--results-dir", str(results), "--quiet"]
    assert main(["run", "--task", "halfcheetah", "--method", "genil", "--demos", "mine", *common]) == 0
    assert sorted(p.name for p in (cache / "demos" / "halfcheetah").iterdir()) == ["imported"]  # no demonstrator trained

    points = load_points(results, "smoke", variant=None)
    assert set(points["variant"]) == {"demos=mine"}
    scored = points[points["role"].isin(["bad", "good", "unseen"])]  # the rest are reward probes
    assert sorted(scored["true_return"]) == pytest.approx(sorted(t.episode_return for t in fixture_set.trajectories))
    (run_dir,) = (cache / "runs" / "smoke" / "halfcheetah" / "genil").iterdir()
    config = json.loads((run_dir / "config.json").read_text())
    sha256 = file_sha256(imported_dir(cache, "halfcheetah", "mine") / "demos.npz")
    assert config["spec"]["demos"] == "mine" and config["imported_demos"] == {"name": "mine", "sha256": sha256}
    spec = RunSpec("halfcheetah", "genil", 0, "smoke", demonstrator=0)
    assert config["key"] != resolve_run(spec, cache).key

    assert main(["grid", "--tasks", "halfcheetah", "--methods", "genil", "--demos", "mine", *common]) == 0
    assert "(cached: fit, extrapolation)" in capsys.readouterr().out

    # A different set under the same name is a different run, never the cached one; its rows may not join the
    # stored rows of that label (one variant label, one configuration), so it needs a label of its own.
    write_folder(tmp_path / "g", fixture_set, 5)
    assert import_cli(capsys, "halfcheetah", tmp_path / "g", "mine", cache, "--replace")[0] == 0
    capsys.readouterr()
    assert main(["run", "--task", "halfcheetah", "--method", "genil", "--demos", "mine", *common]) == 2
    assert "one variant label names one configuration" in capsys.readouterr().err
    assert main(["run", "--task", "halfcheetah", "--method", "genil", "--demos", "mine", "--variant", "mine-2",
                 *common]) == 0
    assert len(list((cache / "runs" / "smoke" / "halfcheetah" / "genil").iterdir())) == 2


def test_an_episode_too_large_to_unpack_is_refused_before_it_is_read(tmp_path, capsys, fixture_set, monkeypatch):
    """The unpacked size is read from the .npz's directory, so an episode of many GB is refused without
    allocating it (here the limit is lowered below the fixture's episodes)."""
    from genil.demos import importers

    monkeypatch.setattr(importers, "MAX_EPISODE_BYTES", 10_000)
    cache = tmp_path / "cache"
    code, out, err = import_cli(capsys, "halfcheetah", write_folder(tmp_path / "big", fixture_set, 3), "mine", cache)
    assert code == 2 and out == "" and err.count("\n") == 1
    assert "MiB, more than one episode may hold (0.0 MiB); split it into episodes, one per file" in err
    assert not (cache / "imported").exists()
