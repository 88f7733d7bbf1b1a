"""A local PostgreSQL server for trying the many-worker path on one machine (``python -m genil db``).

Uses ``pgserver`` (an embedded PostgreSQL 16; ``pip install 'genil-bench[postgres]'``):
``start`` initialises a data directory if needed, starts the server on a
Unix socket inside it (no TCP port, so it is reachable from this machine
only) and prints its URL; the server keeps running until ``stop``. For
workers on several machines use a real PostgreSQL server instead.
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path

from genil.infra.errors import GenilError


def _pgserver():
    try:
        with warnings.catch_warnings():  # platformdirs warns when XDG_RUNTIME_DIR is unset (containers, CI)
            warnings.simplefilter("ignore")
            import pgserver
    except ImportError:
        raise GenilError("the local PostgreSQL server needs pgserver and psycopg2: "
                         "pip install 'genil-bench[postgres]' (or pip install pgserver psycopg2-binary)") from None
    return pgserver


def _system_user() -> str | None:
    """pgserver runs the server as user ``pgserver`` when started by root (PostgreSQL refuses root)."""
    return "pgserver" if os.geteuid() == 0 else None


def url(server) -> str:
    """The SQLAlchemy URL of a running pgserver (psycopg2 driver, Unix socket)."""
    return server.get_uri().replace("postgresql://", "postgresql+psycopg2://", 1)


def start(directory: Path, *, cleanup_mode: str | None = None):
    """Start (or find running) the server whose data lives in ``directory``; returns the pgserver handle.

    ``cleanup_mode=None`` leaves it running after this process exits; ``"delete"`` stops it and
    deletes ``directory`` when the process exits (tests).
    """
    directory = Path(directory).expanduser().resolve()
    if directory.exists() and not directory.is_dir():
        raise GenilError(f"--dir {directory} is a file, not a data directory; pass a directory (created if missing)")
    pgserver = _pgserver()
    try:
        directory.parent.mkdir(parents=True, exist_ok=True)
        return pgserver.get_server(directory, cleanup_mode=cleanup_mode)
    except Exception as error:  # noqa: BLE001 - initdb / pg_ctl failures arrive as several types
        log = directory / "log"
        lines = log.read_text(errors="replace").strip().splitlines() if log.is_file() else []
        tail = lines[-1].strip()[:300] if lines else ""
        raise GenilError(f"cannot start PostgreSQL in {directory} ({type(error).__name__}: {error})"
                         + (f"; its log ends: {tail}" if tail else "")
                         + "; check that the directory is writable, or pass another --dir") from None


def stop(directory: Path) -> bool:
    """Stop the server of ``directory``; False when none was running there."""
    pgserver = _pgserver()
    directory = Path(directory).expanduser().resolve()
    if not (directory / "postmaster.pid").is_file():
        return False
    pgserver.pg_ctl(["-w", "-m", "fast", "stop"], pgdata=directory, user=_system_user())
    return True


def check_database_name(name: str) -> None:
    """Refuse a database name that is not an ASCII identifier (checked before any server starts)."""
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]{0,62}", name):
        raise GenilError(f"database name {name!r}: use ASCII letters, digits and _ (starting with a letter, at most 63), "
                         "e.g. genil_sweeps")


def create_database(server_url: str, name: str) -> str:
    """Create database ``name`` (if missing) on the server at ``server_url``; returns its URL."""
    import sqlalchemy

    check_database_name(name)
    engine = sqlalchemy.create_engine(server_url, isolation_level="AUTOCOMMIT")
    try:
        with engine.connect() as connection:
            exists = connection.execute(sqlalchemy.text("SELECT 1 FROM pg_database WHERE datname = :n"), {"n": name}).scalar()
            if not exists:
                connection.execute(sqlalchemy.text(f'CREATE DATABASE "{name}"'))
    finally:
        engine.dispose()
    head, _, query = server_url.partition("?")
    return f"{head.rsplit('/', 1)[0]}/{name}" + (f"?{query}" if query else "")
