"""Demo sets kept beside the rows they made, so a run can resume on another machine or after the cache is gone.

A demonstrator retrained on another CPU is another demonstrator (its cache key says what was computed,
not where). Rows of one cell made over several sessions must therefore come from the same arrays:
``python -m genil demos archive`` copies cached demo sets to ``<results>/<preset>/demo_sets/<task>/<key>.npz``
(committed with the rows), and ``python -m genil demos restore`` puts them back in a cache under the same
key, where every command finds them as if trained there. A restore never replaces a different cached set:
it names both files and stops. Only the demo set travels (what fitting, the extrapolation stage and the
normalised score read); the demonstrator's PPO checkpoints stay in the cache that trained them.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from genil.configuration.config import ExperimentConfig
from genil.core.data import DemoSet
from genil.core.tasks import get_task
from genil.infra.errors import DataError
from genil.infra.store import atomic_write, file_sha256, locked, write_json
from genil.pipeline.demos import demos_dir, demos_key, summarise
from genil.pipeline.exports import cached_demo_set

ARCHIVE_DIR = "demo_sets"


def archive_dir(results_dir: Path, preset: str) -> Path:
    return Path(results_dir) / preset / ARCHIVE_DIR


def archive_demos(config: ExperimentConfig, cache_dir: Path, results_dir: Path, demonstrators: list[int]) -> list[Path]:
    """Copy the cached demo sets of ``demonstrators`` to the archive; returns their archived paths.

    Raises :class:`DataError` (before copying any) when one is not cached, or when the archive already
    holds a different set under its key.
    """
    task = get_task(config.task)
    sources = []
    for demonstrator in demonstrators:
        cached_demo_set(config, cache_dir, demonstrator)  # names the command when it is missing
        key = demos_key(task, config.demos, demonstrator)
        source = demos_dir(cache_dir, task, config.demos, demonstrator) / "demos.npz"
        target = archive_dir(results_dir, config.preset) / task.name / f"{key}.npz"
        if target.is_file() and file_sha256(target) != file_sha256(source):
            raise DataError(f"{target} holds another demo set for {task.name} demonstrator {demonstrator} than the "
                            f"cache's {source}; its rows were made from the archived one: restore it "
                            f"(`python -m genil demos restore`) instead of archiving this one")
        sources.append((source, target))
    for source, target in sources:
        if not target.is_file():
            atomic_write(target, lambda tmp, source=source: shutil.copyfile(source, tmp))
    return [target for _, target in sources]


def _archived_set(path: Path, task: str) -> DemoSet:
    demo_set = DemoSet.load(path)
    spec = get_task(task)
    demo_set.check_task(spec.name, spec.observation_shape, str(path))
    if demo_set.metadata.get("key") != path.stem:
        raise DataError(f"{path} holds the demo set of key {demo_set.metadata.get('key')!r}, not {path.stem!r}; "
                        "an archived set is named by its key: archive it again with `python -m genil demos archive`")
    return demo_set


def restore_demos(cache_dir: Path, results_dir: Path, preset: str, tasks: list[str] | None = None) -> list[tuple[Path, bool]]:
    """Put every archived demo set of ``preset`` (``tasks``: theirs only) into the cache.

    Returns (cache path, whether it was copied now) per set; one already cached with the same bytes is left.
    Raises :class:`DataError` when the cache holds a different set under an archived key.
    """
    root = archive_dir(results_dir, preset)
    restored = []
    for task_dir in sorted(p for p in root.glob("*") if p.is_dir() and (tasks is None or p.name in tasks)):
        for path in sorted(task_dir.glob("*.npz")):
            demo_set = _archived_set(path, task_dir.name)
            directory = Path(cache_dir) / "demos" / task_dir.name / path.stem
            target = directory / "demos.npz"
            with locked(directory):
                if target.is_file():
                    if file_sha256(target) != file_sha256(path):
                        raise DataError(
                            f"the cache's {target} differs from the archived {path} (demonstrator "
                            f"{demo_set.metadata.get('demonstrator')}, trained on another machine or retrained here); "
                            "the archived set made the committed rows: move the cache entry aside, then restore again")
                    restored.append((target, False))
                    continue
                atomic_write(target, lambda tmp, path=path: shutil.copyfile(path, tmp))
                write_json(directory / "summary.json", summarise(demo_set))
                restored.append((target, True))
    if tasks is not None and not restored:
        raise DataError(f"{root} holds no archived demo sets for {', '.join(tasks)}; archive them where they were "
                        "trained with `python -m genil demos archive`")
    return restored
