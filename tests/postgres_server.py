"""The test session's embedded PostgreSQL (pgserver), watched so that it never outlives the test run.

pgserver stops and deletes a server started with ``cleanup_mode="delete"`` when the process that
started it exits normally (atexit); a test run killed from outside (a CI timeout, SIGKILL) runs no
atexit, and its server would run on. So :func:`start_watched` also starts a watchdog process, in a
session of its own so that a signal to the test run's process group does not reach it, which waits
for the test process to end and then stops the server and deletes its directory.

``python postgres_server.py PID DIRECTORY`` is that watchdog. Not collected by pytest itself.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
POLL_S = 0.5


def _start_time(pid: int) -> str | None:
    """The kernel's start time of live process ``pid`` (None once it has ended: gone or a zombie)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return None if fields[0] in ("Z", "X") else fields[19]


def start_watched(directory: Path):
    """Start a server in ``directory`` (deleted with it); returns the pgserver handle and the watchdog process.

    Stop the watchdog (``terminate()``) after the server's own cleanup when the test run ends normally.
    """
    from genil.infra import db

    server = db.start(directory, cleanup_mode="delete")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    watchdog = subprocess.Popen([sys.executable, __file__, str(os.getpid()), str(directory)], env=env,
                                start_new_session=True, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    return server, watchdog


def watch(pid: int, directory: Path) -> None:
    """Wait for process ``pid`` to end, then stop the server of ``directory`` and delete its parent folder."""
    from genil.infra import db

    started = _start_time(pid)
    while started is not None and _start_time(pid) == started:  # the same process (a reused pid is another one)
        time.sleep(POLL_S)
    if (directory / "postmaster.pid").is_file():
        db.stop(directory)
    shutil.rmtree(directory.parent, ignore_errors=True)


if __name__ == "__main__":
    watch(int(sys.argv[1]), Path(sys.argv[2]))
