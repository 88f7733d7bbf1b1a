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
demonstrator's PPO checkpoints stay in the cache that trained them. A set larger than :data:`PART_BYTES`
(Atari frames) is archived as consecutive byte parts ``<key>.npz.part000``, ``.part001``, ... so that no
tracked file is large; a restore joins them and checks the joined set as any other.
"""

from __future__ import annotations

import shutil
import tempfile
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
PART_BYTES = 4 * 2**20
"""The largest archived file: a demo set above it is stored in parts of at most this many bytes."""
PART_SUFFIX = ".part"


def archive_dir(results_dir: Path, preset: str) -> Path:
    return Path(results_dir) / preset / ARCHIVE_DIR


def _parts(target: Path) -> list[Path]:
    """The archived parts of the set ``target`` names (``<key>.npz``), in order; empty when it is one file."""
    return sorted(target.parent.glob(f"{target.name}{PART_SUFFIX}[0-9][0-9][0-9]"))


def _archived_files(target: Path) -> list[Path]:
    """The file(s) holding the archived set ``target``: itself, or its parts; empty when it is not archived."""
    return [target] if target.is_file() else _parts(target)


def _joined_sha256(files: list[Path]) -> str:
    if len(files) == 1:
        return file_sha256(files[0])
    with tempfile.TemporaryDirectory() as scratch:
        return file_sha256(_join(files, Path(scratch) / files[0].name.partition(PART_SUFFIX)[0]))


def _join(files: list[Path], path: Path) -> Path:
    """Write the concatenated bytes of ``files`` to ``path`` (atomically); returns ``path``."""
    def write(tmp: Path) -> None:
        with tmp.open("wb") as out:
            for part in files:
                out.write(part.read_bytes())

    atomic_write(path, write)
    return path


def _store(source: Path, target: Path) -> list[Path]:
    """Copy ``source`` to ``target``, or to its parts when larger than :data:`PART_BYTES`; returns the files."""
    if source.stat().st_size <= PART_BYTES:
        atomic_write(target, lambda tmp: shutil.copyfile(source, tmp))
        return [target]
    written = []
    with source.open("rb") as handle:
        for index, chunk in enumerate(iter(lambda: handle.read(PART_BYTES), b"")):
            part = target.with_name(f"{target.name}{PART_SUFFIX}{index:03d}")
            atomic_write(part, lambda tmp, chunk=chunk: tmp.write_bytes(chunk))
            written.append(part)
    return written


def archive_demos(config: ExperimentConfig, cache_dir: Path, results_dir: Path, demonstrators: list[int]) -> list[Path]:
    """Copy the cached demo sets of ``demonstrators`` to the archive; returns their archived files (parts included).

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
        archived = _archived_files(target)
        if archived and _joined_sha256(archived) != file_sha256(source):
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
    files = []
    for source, target in sources:
        files += _archived_files(target) or _store(source, target)
    if missing_rows:
        record_demonstrators(results_dir, config.preset, pd.concat(missing_rows, ignore_index=True))
    return files


def _archived_set(whole: Path, path: Path, task: str, recorded: pd.DataFrame) -> DemoSet:
    """The archived set ``path`` (its bytes in the file ``whole``), checked against its task and the demonstrator
    rows ``recorded``."""
    if task not in TASKS:
        raise DataError(f"{path.parent} is not the folder of a task ({unknown_name('task', task, list(TASKS))}); "
                        "move it out of the archive")
    try:
        demo_set = DemoSet.load(whole, remedy="take the archived set from version control")
    except DataError as error:
        if whole == path:
            raise
        # name the archived set, not the file its parts were joined into
        raise DataError(str(error).replace(str(whole), f"{path} (joined from its parts)")) from None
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
                if tasks is None or task_dir.name in tasks for path in _archived_sets(task_dir)]
    if not archived:
        raise DataError(f"{root} holds no archived demo sets{' for ' + ', '.join(tasks) if tasks else ''}; archive "
                        "them where they were trained with `python -m genil demos archive`")
    with tempfile.TemporaryDirectory() as scratch:
        checked = []
        for index, (task, path) in enumerate(archived):  # every set checked before any is written
            whole = _whole(path, Path(scratch) / f"{index}-{path.name}")
            checked.append((task, path, whole, _archived_set(whole, path, task, recorded)))
        return _restore(cache_dir, checked)


def _archived_sets(task_dir: Path) -> list[Path]:
    """Each archived set of a task's folder as its ``<key>.npz`` path (whether one file or parts)."""
    names = {p.name for p in task_dir.glob("*.npz")}
    names |= {p.name.partition(PART_SUFFIX)[0] for p in task_dir.glob(f"*.npz{PART_SUFFIX}[0-9][0-9][0-9]")}
    return [task_dir / name for name in sorted(names)]


def _whole(path: Path, joined: Path) -> Path:
    """``path`` itself when it is one file, else its parts (numbered from 000 without a gap, or a
    :class:`DataError`) joined into the file ``joined``."""
    if path.is_file():
        return path
    parts = _parts(path)
    numbers = {int(p.name.rpartition(PART_SUFFIX)[2]) for p in parts}
    missing = sorted(set(range(max(numbers) + 1)) - numbers)
    if missing:
        raise DataError(f"{path} is archived in parts, and part {', '.join(f'{n:03d}' for n in missing)} of "
                        f"000-{max(numbers):03d} is missing; take the parts from version control")
    return _join(parts, joined)


def _restore(cache_dir: Path, checked: list[tuple[str, Path, Path, DemoSet]]) -> list[tuple[Path, bool]]:
    """Copy each checked (task, archived path, file of its bytes, set) into the cache; see :func:`restore_demos`."""
    restored = []
    for task, path, whole, demo_set in checked:
        directory = Path(cache_dir) / "demos" / task / path.stem
        target = directory / "demos.npz"
        with locked(directory):
            if target.is_file():
                if file_sha256(target) != file_sha256(whole):
                    raise DataError(
                        f"the cache's {target} differs from the archived {path} (demonstrator "
                        f"{demo_set.metadata.get('demonstrator')}, trained on another machine or retrained here); "
                        "the archived set made the committed rows: move the cache entry aside, then restore again")
                restored.append((target, False))
                continue
            atomic_write(target, lambda tmp, whole=whole: shutil.copyfile(whole, tmp))
            write_json(directory / "summary.json", summarise(demo_set))
            restored.append((target, True))
    return restored
