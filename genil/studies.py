"""Optuna storage: embedded SQLite by default, any RDB URL or a journal file for many workers."""

from __future__ import annotations

from pathlib import Path

from genil.errors import GenilError


def resolve_storage(storage: str):
    """``sqlite:///path``, ``postgresql://...``, ``mysql://...`` or ``journal:path`` -> Optuna storage."""
    import optuna

    if storage.startswith("journal:"):
        from optuna.storages.journal import JournalFileBackend

        path = Path(storage.removeprefix("journal:"))
        path.parent.mkdir(parents=True, exist_ok=True)
        return optuna.storages.JournalStorage(JournalFileBackend(str(path)))
    if storage.startswith("sqlite:///"):
        Path(storage.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
    try:
        return optuna.storages.RDBStorage(storage, heartbeat_interval=60, grace_period=120)
    except Exception as error:  # noqa: BLE001 - SQLAlchemy raises many types for a bad URL
        raise GenilError(
            f"cannot open Optuna storage {storage!r} ({type(error).__name__}: {error}); "
            "use sqlite:///path.db, postgresql://user:pass@host/db, mysql://... or journal:path.log"
        ) from None


def open_study(storage: str, study_name: str, **kwargs):
    import optuna

    return optuna.create_study(storage=resolve_storage(storage), study_name=study_name, load_if_exists=True, **kwargs)
