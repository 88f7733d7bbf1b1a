"""Optuna storage: embedded SQLite by default, any RDB URL or a journal file for many workers."""

from __future__ import annotations

import time
from pathlib import Path

from genil.errors import GenilError
from genil.store import locked


def _open(storage: str):
    import optuna

    if storage.startswith("journal:"):
        from optuna.storages.journal import JournalFileBackend

        path = Path(storage.removeprefix("journal:"))
        path.parent.mkdir(parents=True, exist_ok=True)
        return optuna.storages.JournalStorage(JournalFileBackend(str(path)))
    return optuna.storages.RDBStorage(storage, heartbeat_interval=60, grace_period=120)


def resolve_storage(storage: str, attempts: int = 4):
    """``sqlite:///path``, ``postgresql://...``, ``mysql://...`` or ``journal:path`` -> Optuna storage.

    Safe for several workers starting at once: Optuna creates an RDB's tables
    on first use and two processes doing that together collide ("table ...
    already exists"), so a local SQLite file is opened under a file lock and
    any other URL is retried a few times.
    """
    for attempt in range(attempts):
        try:
            if storage.startswith("sqlite:///") and storage != "sqlite:///:memory:":
                path = Path(storage.removeprefix("sqlite:///"))
                path.parent.mkdir(parents=True, exist_ok=True)
                with locked(path):
                    return _open(storage)
            return _open(storage)
        except Exception as error:  # noqa: BLE001 - SQLAlchemy and the OS raise many types for a bad URL
            if "already exists" in str(error) and attempt < attempts - 1:
                time.sleep(0.5 + attempt)
                continue
            raise GenilError(
                f"cannot open Optuna storage {storage!r} ({type(error).__name__}: {error}); "
                "use sqlite:///path.db, postgresql://user:pass@host/db, mysql://... or journal:path.log"
            ) from None
    raise AssertionError("unreachable")


def open_study(storage: str, study_name: str, **kwargs):
    import optuna

    return optuna.create_study(storage=resolve_storage(storage), study_name=study_name, load_if_exists=True, **kwargs)
