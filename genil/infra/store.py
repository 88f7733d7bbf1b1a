"""Atomic file writes, content hashes and locks shared by every writer.

Nothing a reader trusts is ever half-written: each file is written to a
temporary sibling and moved into place with ``os.replace``.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import tempfile
import threading
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

from genil.infra.errors import GenilError

_UMASK_LOCK = threading.Lock()

DEFAULT_RESULTS = Path("results")
"""Where the tidy tables go unless ``--results-dir`` says otherwise."""


def _umask() -> int:
    """This process's umask (read by setting it and back: there is no getter)."""
    with _UMASK_LOCK:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def write_failure(error: BaseException) -> str | None:
    """Why a write failed when ``error`` says the storage refused it (full disk, quota, read-only, ...), else None.

    torch's zip writer reports a failed write as a RuntimeError of its own, not as an OSError.
    """
    if isinstance(error, OSError):
        return error.strerror or str(error)
    if isinstance(error, RuntimeError) and any(s in str(error) for s in ("PytorchStreamWriter", "inline_container")):
        return "the file could not be written out (is the disk full?)"
    return None


def cannot_write(path: Path, reason: str) -> GenilError:
    return GenilError(f"cannot write {path}: {reason}; free space there or choose another directory, then run the "
                      f"command again ({Path(path).name} was left as it was)")


def atomic_write(path: Path, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp_path)``, then rename ``tmp_path`` onto ``path``.

    The temporary file lives in the same folder (same filesystem) and keeps
    ``path``'s suffix so that writers keyed on the suffix (numpy, pandas)
    do not append another one. The file gets the mode the umask gives any
    new file (not mkstemp's 0600), so a shared folder stays readable. A
    ``path`` that is a symbolic link is written through: its target is
    replaced, the link kept. On any error the temporary file is removed and
    ``path`` is left as it was; a storage failure (e.g. a full disk) is a
    :class:`GenilError` naming the path.
    """
    with _staged(path, write) as (target, tmp):
        os.replace(tmp, target)
    return target


def write_all(writes: Mapping[Path, Callable[[Path], None]]) -> None:
    """:func:`atomic_write` of several files that belong together (a report's Markdown and its CSV): every one is
    written to its temporary sibling before any is moved into place, so a full disk leaves all of them as they were."""
    with contextlib.ExitStack() as stack:
        staged = [stack.enter_context(_staged(path, write)) for path, write in writes.items()]
        for target, tmp in staged:
            os.replace(tmp, target)


@contextlib.contextmanager
def _staged(path: Path, write: Callable[[Path], None]) -> Iterator[tuple[Path, Path]]:
    """``(target, tmp)``: ``write(tmp)`` done into a temporary sibling of ``path`` (its real path), for the caller to
    move into place; the temporary file is removed on the way out. See :func:`atomic_write`."""
    path = Path(os.path.realpath(path)) if Path(path).is_symlink() else Path(path)
    if path.is_dir():
        raise GenilError(f"{path} is a directory, so the file cannot be written there; move it away "
                         "(nothing was written)")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    except OSError as error:
        raise GenilError(f"cannot write to {path.parent}: {error.strerror}; choose a writable directory") from None
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        # mkstemp creates 0600; a shared results folder needs the mode any other new file would get.
        os.chmod(tmp, 0o666 & ~_umask())
        yield path, tmp
    except Exception as error:
        if (reason := write_failure(error)) is None:
            raise
        raise cannot_write(path, reason) from None
    finally:
        tmp.unlink(missing_ok=True)


def write_json(path: Path, data: Any) -> Path:
    """Atomically write ``data`` as indented, key-sorted JSON."""
    text = json.dumps(data, indent=2, sort_keys=True, default=str) + "\n"
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def write_text(path: Path, text: str) -> Path:
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def write_texts(files: Mapping[Path, str]) -> None:
    """Write ``files`` (path -> text) all or none (:func:`write_all`)."""
    write_all({path: (lambda tmp, text=text: tmp.write_text(text)) for path, text in files.items()})


def content_hash(data: Any, length: int = 12) -> str:
    """Short sha256 of the canonical JSON of ``data``."""
    canonical = json.dumps(data, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(canonical.encode()).hexdigest()[:length]


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


@contextlib.contextmanager
def locked(path: Path) -> Iterator[None]:
    """Hold an exclusive advisory lock on ``path.lock`` (processes on one host)."""
    lock_path = Path(f"{path}.lock")
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_path, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def check_writable(directory: Path, what: str) -> None:
    """Fail fast, before any compute, when ``directory`` cannot take new files."""
    directory = Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=directory, prefix=".write-check-"):
            pass
    except OSError as error:
        raise GenilError(f"{what} {directory} is not writable ({error.strerror}); pass a writable directory") from None
