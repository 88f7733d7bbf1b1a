"""Optuna storage shared by many workers, and the worker-fault machinery of the grid and the sweep.

Storage: embedded SQLite by default, any RDB URL (PostgreSQL, MySQL) or a
journal file. A running trial must show that its worker is alive; a RUNNING
trial that stops doing so for :data:`STALE_AFTER_BEATS` heartbeats is failed
by any live worker, so that its work is done again.

- On an RDB opened with ``resolve_storage(url, heartbeat=...)`` Optuna does
  it: ``RDBStorage(heartbeat_interval, grace_period,
  heartbeat_stale_trial_callback)``; :meth:`optuna.study.Study.optimize`
  records the beats and fails stale trials (``optuna.storages.fail_stale_trials``),
  judged on the database's clock. The sweep runs its trials this way.
- Elsewhere (a journal file: Optuna 5.1's ``JournalStorage`` has no
  heartbeat; the grid's ask-and-tell loop, which Optuna's heartbeat does not
  serve) a worker beats itself: :class:`Heartbeat` bumps a counter in the
  trial's ``heartbeat`` user attribute, and :class:`StaleWatch` fails a trial
  whose counter has not moved, judged on the watching worker's own clock.

A worker that loses its database connection stops with a
:class:`GenilError` saying how to resume; a database restarted while no call
is in flight is reconnected to transparently (``pool_pre_ping``).
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from genil.infra.errors import ConfigError, GenilError
from genil.infra.progress import Log
from genil.infra.store import locked

HEARTBEAT_ATTR = "heartbeat"
STALE_AFTER_BEATS = 4
MAX_HEARTBEAT_S = 3600.0


def check_heartbeat(seconds: float) -> None:
    if not (math.isfinite(seconds) and 0 < seconds <= MAX_HEARTBEAT_S):
        raise ConfigError(f"--heartbeat must be a number of seconds in (0, {MAX_HEARTBEAT_S:g}], got {seconds}; "
                          "the default is 30")


def optuna_beats(storage: str) -> bool:
    """Whether Optuna records the heartbeats on this storage URL: on an RDB yes, on a ``journal:`` file no."""
    return not storage.startswith("journal:")


def rdb_heartbeat(seconds: float) -> int:
    """The heartbeat interval of an RDB storage: Optuna takes whole seconds, so ``seconds`` is rounded up."""
    return max(1, math.ceil(seconds))


@contextlib.contextmanager
def optuna_experimental() -> Iterator[None]:
    """Use Optuna's heartbeat and stale-trial retry without its ExperimentalWarning (they are marked so since 2.8)."""
    import optuna

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        yield


def _postgres_driver(storage: str) -> str:
    """``postgresql://`` names SQLAlchemy's default driver (psycopg 3); use psycopg2 when only it is installed."""
    if not storage.startswith("postgresql://"):
        return storage
    try:
        import psycopg  # noqa: F401
    except ImportError:
        return "postgresql+psycopg2://" + storage.removeprefix("postgresql://")
    return storage


StaleCallback = Callable[[Any, Any], None]  # (study, the FrozenTrial just failed as stale)


def _open(storage: str, heartbeat: float | None, on_stale: StaleCallback | None):
    import optuna

    if storage.startswith("journal:"):
        from optuna.storages.journal import JournalFileBackend

        path = Path(storage.removeprefix("journal:"))
        path.parent.mkdir(parents=True, exist_ok=True)
        return optuna.storages.JournalStorage(JournalFileBackend(str(path)))
    # A server restarted between two calls leaves dead pooled connections: test each before use.
    kwargs: dict[str, Any] = {} if storage.startswith("sqlite") else {"engine_kwargs": {"pool_pre_ping": True}}
    if heartbeat is not None:
        interval = rdb_heartbeat(heartbeat)
        kwargs.update(heartbeat_interval=interval, grace_period=STALE_AFTER_BEATS * interval,
                      heartbeat_stale_trial_callback=on_stale)
    with optuna_experimental():
        return optuna.storages.RDBStorage(_postgres_driver(storage), **kwargs)


def resolve_storage(storage: str, attempts: int = 4, *, heartbeat: float | None = None,
                    on_stale: StaleCallback | None = None):
    """``sqlite:///path``, ``postgresql://...``, ``mysql://...`` or ``journal:path`` -> Optuna storage.

    ``heartbeat`` (seconds) turns on Optuna's heartbeat on an RDB (beats every
    :func:`rdb_heartbeat` seconds, stale after :data:`STALE_AFTER_BEATS` of
    them; ``on_stale`` is called for each trial Optuna fails so); a journal
    ignores both (see the module docstring).

    Safe for several workers starting at once: Optuna creates an RDB's tables
    on first use and two processes doing that together collide ("table ...
    already exists", or a duplicate key in the catalogue), so a local SQLite
    file is opened under a file lock and any other URL is retried a few times.
    """
    for attempt in range(attempts):
        try:
            if storage.startswith("sqlite:///") and (path := storage_file(storage)) is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                with locked(path):
                    return _open(storage, heartbeat, on_stale)
            return _open(storage, heartbeat, on_stale)
        except Exception as error:  # noqa: BLE001 - SQLAlchemy and the OS raise many types for a bad URL
            if any(s in str(error) for s in ("already exists", "duplicate key")) and attempt < attempts - 1:
                time.sleep(0.5 + attempt)
                continue
            raise GenilError(
                f"cannot open Optuna storage {redact(storage)!r} ({type(error).__name__}: {error}); "
                "use sqlite:///path.db, postgresql://user:pass@host/db, mysql://... or journal:path.log"
            ) from None
    raise AssertionError("unreachable")


def storage_file(storage: str) -> Path | None:
    """The local file behind a ``sqlite:///path`` or ``journal:path`` storage URL (None for a server or memory)."""
    if storage.startswith("journal:"):
        return Path(storage.removeprefix("journal:"))
    if storage.startswith("sqlite:///") and storage != "sqlite:///:memory:":
        return Path(storage.removeprefix("sqlite:///"))
    return None


def open_study(storage: str, study_name: str, **kwargs):
    import optuna

    return optuna.create_study(storage=resolve_storage(storage), study_name=study_name, load_if_exists=True, **kwargs)


def redact(url: str) -> str:
    """The storage URL without its password, for logs and messages."""
    head, at, tail = url.rpartition("@")
    if not at or "://" not in head:
        return url
    scheme, _, credentials = head.partition("://")
    user = credentials.split(":", 1)[0]
    return f"{scheme}://{user}:***@{tail}" if ":" in credentials else url


def _lost_connection(error: BaseException | None) -> BaseException | None:
    """The SQLAlchemy connection error behind ``error``, if any.

    Optuna wraps it in StorageInternalError (``__cause__``), and ``Study.optimize``
    may raise another error while it handles one (``__context__``); an error
    raised ``from None`` (e.g. :func:`resolve_storage`'s) has already said what it means.
    """
    from sqlalchemy.exc import InterfaceError, OperationalError

    while error is not None:
        if isinstance(error, (OperationalError, InterfaceError)):
            return error
        error = error.__cause__ if error.__cause__ is not None or error.__suppress_context__ else error.__context__
    return None


@contextlib.contextmanager
def storage_connection(storage: str) -> Iterator[None]:
    """Turn a lost database connection into a :class:`GenilError` that says how to resume.

    A background thread that loses the connection (Optuna's heartbeat thread) ends quietly meanwhile:
    the worker's own next call meets the same loss and says it once.
    """
    previous = threading.excepthook

    def quiet(args) -> None:
        if _lost_connection(args.exc_value) is None:
            previous(args)

    threading.excepthook = quiet
    try:
        yield
    except Exception as error:
        cause = _lost_connection(error)
        if cause is None:
            raise
        orig = getattr(cause, "orig", None) or cause
        first = (str(orig).strip().splitlines() or [type(orig).__name__])[0]
        raise GenilError(
            f"lost the connection to the Optuna storage {redact(storage)!r} ({type(cause).__name__}: {first}); "
            "no finished trial is lost. Restart this worker with the same command once the database is back: "
            f"its running trial is marked failed after {STALE_AFTER_BEATS} missed heartbeats and run again"
        ) from None
    finally:
        threading.excepthook = previous


def mark_worker(trial) -> None:
    """Record which process runs ``trial`` (user attribute ``worker``: ``host:pid``)."""
    trial.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")


class Heartbeat:
    """Bumps the trial's ``heartbeat`` counter every ``interval`` seconds while the trial runs."""

    def __init__(self, trial, interval: float, log: Log):
        self.trial, self.interval, self.log = trial, interval, log
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._beat, name=f"heartbeat-{trial.number}", daemon=True)

    def __enter__(self) -> Heartbeat:
        mark_worker(self.trial)
        self.trial.set_user_attr(HEARTBEAT_ATTR, 0)
        self.thread.start()
        return self

    def _beat(self) -> None:
        import optuna

        beat, warned = 0, False
        while not self.stop.wait(self.interval):
            beat += 1
            try:
                self.trial.set_user_attr(HEARTBEAT_ATTR, beat)
            except optuna.exceptions.UpdateFinishedTrialError:
                return
            except Exception as error:  # noqa: BLE001 - a storage hiccup must not kill the trial
                if not warned:
                    self.log(f"trial {self.trial.number}: heartbeat failed ({type(error).__name__}: {error}); retrying")
                    warned = True

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join()


class StaleWatch:
    """Fails RUNNING trials whose heartbeat has not moved for ``grace`` seconds of this worker's clock.

    Judged on this worker's own monotonic clock, so clocks of different
    machines never need to agree. ``on_failed(study, trial)`` is called for
    each trial this worker failed (not for one another worker failed first).
    """

    def __init__(self, grace: float, log: Log, what: str, on_failed: StaleCallback | None = None):
        self.grace, self.log, self.what, self.on_failed = grace, log, what, on_failed
        self.seen: dict[int, tuple[Any, float]] = {}

    def check(self, study) -> int:
        import optuna
        from optuna.trial import TrialState

        now = time.monotonic()
        failed = 0
        running = study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
        alive = set()
        for trial in running:
            alive.add(trial.number)
            beat = (trial.user_attrs.get(HEARTBEAT_ATTR), trial.user_attrs.get("worker"))
            previous = self.seen.get(trial.number)
            if previous is None or previous[0] != beat:
                self.seen[trial.number] = (beat, now)
                continue
            if now - previous[1] <= self.grace:
                continue
            self.seen.pop(trial.number, None)
            try:
                frozen = study.tell(trial.number, state=TrialState.FAIL)
            except (ValueError, optuna.exceptions.UpdateFinishedTrialError):
                continue  # another worker finished it meanwhile
            failed += 1
            self.log(f"{self.what}: trial {trial.number} of worker {beat[1]} has had no heartbeat "
                     f"for {self.grace:g} s (worker died?); marked FAIL so that its slot is run again")
            if self.on_failed is not None:
                self.on_failed(study, frozen)
        for number in list(self.seen):
            if number not in alive:
                del self.seen[number]
        return failed
