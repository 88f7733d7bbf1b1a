"""Demo sets kept beside the rows they made, so a run can resume on another machine or after the cache is gone.

A demonstrator retrained on another CPU is another demonstrator (its cache key says what was computed,
not where). Rows of one cell made over several sessions must therefore come from the same arrays:
``python -m genil demos archive`` copies cached demo sets to ``<results>/<preset>/demo_sets/<task>/<key>.npz``
(committed with the rows), and ``python -m genil demos restore`` puts them back in a cache under the same
key, where every command finds them as if trained there. A restore never replaces a different cached set:
it names both files and stops. It checks every archived set against the demonstrator rows of its key
(``demonstrators.parquet`` beside the archive: each trajectory's length and true return) before it writes
any, so an edited archive is refused; ``demos archive`` records those rows when they are missing. Only
the demo set travels (what fitting, the extrapolation stage and the normalised score read); the
demonstrator's PPO checkpoints stay in the cache that trained them.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pandas as pd

from genil.configuration.config import ExperimentConfig
from genil.core.data import DemoSet
from genil.core.tasks import TASKS, get_task
from genil.demos.demonstrator_table import demonstrator_rows, matches_rows, rows_of
from genil.demos.demonstrator_table import load as load_demonstrators
from genil.demos.demonstrator_table import record as record_demonstrators
from genil.demos.export import cached_demo_set
from genil.demos.training import demos_dir, demos_key, summarise
from genil.infra.errors import DataError, unknown_name
from genil.infra.provenance import code_version
from genil.infra.store import atomic_write, file_sha256, locked, write_json

ARCHIVE_DIR = "demo_sets"


def archive_dir(results_dir: Path, preset: str) -> Path:
    return Path(results_dir) / preset / ARCHIVE_DIR


def archive_demos(config: ExperimentConfig, cache_dir: Path, results_dir: Path, demonstrators: list[int]) -> list[Path]:
    """Copy the cached demo sets of ``demonstrators`` to the archive; returns their archived paths.

    Raises :class:`DataError` (before copying any) when one is not cached, when the archive already holds a
    different set under its key, or when the demonstrator rows of ``results_dir`` recorded another set; rows
    missing there are recorded, so that a restore can check the archive against them.
    """
    task = get_task(config.task)
    recorded = load_demonstrators(results_dir, config.preset)
    sources, missing_rows = [], []
    for demonstrator in demonstrators:
        demo_set = cached_demo_set(config, cache_dir, demonstrator)  # names the command when it is missing
        key = demos_key(task, config.demos, demonstrator)
        source = demos_dir(cache_dir, task, config.demos, demonstrator) / "demos.npz"
        target = archive_dir(results_dir, config.preset) / task.name / f"{key}.npz"
        if target.is_file() and file_sha256(target) != file_sha256(source):
            raise DataError(f"{target} holds another demo set for {task.name} demonstrator {demonstrator} than the "
                            f"cache's {source}; its rows were made from the archived one: restore it "
                            f"(`python -m genil demos restore`) instead of archiving this one")
        rows = rows_of(recorded, task.name, key)
        if rows.empty:
            missing_rows.append(demonstrator_rows(config.preset, demo_set, config.demos, demonstrator, key,
                                                  code_version()))
        elif not matches_rows(rows, demo_set):
            raise DataError(f"the demonstrator rows of {task.name} demonstrator {demonstrator} in {results_dir} "
                            f"recorded another demo set than the cache's; restore the recorded one "
                            "(`python -m genil demos restore`) instead of archiving this one")
        sources.append((source, target))
    for source, target in sources:
        if not target.is_file():
            atomic_write(target, lambda tmp, source=source: shutil.copyfile(source, tmp))
    if missing_rows:
        record_demonstrators(results_dir, config.preset, pd.concat(missing_rows, ignore_index=True))
    return [target for _, target in sources]


def _archived_set(path: Path, task: str, recorded: pd.DataFrame) -> DemoSet:
    """The archived set at ``path``, checked against its task and the demonstrator rows ``recorded``."""
    if task not in TASKS:
        raise DataError(f"{path.parent} is not the folder of a task ({unknown_name('task', task, list(TASKS))}); "
                        "move it out of the archive")
    demo_set = DemoSet.load(path)
    spec = get_task(task)
    demo_set.check_task(spec.name, spec.observation_shape, str(path))
    if demo_set.metadata.get("key") != path.stem:
        raise DataError(f"{path} holds the demo set of key {demo_set.metadata.get('key')!r}, not {path.stem!r}; "
                        "an archived set is named by its key: archive it again with `python -m genil demos archive`")
    rows = rows_of(recorded, task, path.stem)
    if rows.empty:
        raise DataError(f"{path} has no demonstrator rows (demos key {path.stem}) in the demonstrators table beside "
                        "it to check it against; archive it from the results folder that holds its rows")
    if not matches_rows(rows, demo_set):
        raise DataError(f"{path} is not the demo set its demonstrator rows recorded (a trajectory's length or true "
                        "return differs): it was edited or replaced; take it from version control")
    return demo_set


def restore_demos(cache_dir: Path, results_dir: Path, preset: str, tasks: list[str] | None = None) -> list[tuple[Path, bool]]:
    """Put every archived demo set of ``preset`` (``tasks``: theirs only) into the cache.

    Returns (cache path, whether it was copied now) per set; one already cached with the same bytes is left.
    Raises :class:`DataError` when the cache holds a different set under an archived key.
    """
    root = archive_dir(results_dir, preset)
    if not root.is_dir():
        raise DataError(f"{root} does not exist: no demo sets are archived for preset {preset} in {results_dir}; "
                        "give the --results-dir and --preset they were archived with")
    recorded = load_demonstrators(results_dir, preset)
    archived = [(task_dir.name, path) for task_dir in sorted(p for p in root.glob("*") if p.is_dir())
                if tasks is None or task_dir.name in tasks for path in sorted(task_dir.glob("*.npz"))]
    if not archived:
        raise DataError(f"{root} holds no archived demo sets{' for ' + ', '.join(tasks) if tasks else ''}; archive "
                        "them where they were trained with `python -m genil demos archive`")
    checked = [(task, path, _archived_set(path, task, recorded)) for task, path in archived]  # all, before any write
    restored = []
    for task, path, demo_set in checked:
        directory = Path(cache_dir) / "demos" / task / path.stem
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
    return restored
