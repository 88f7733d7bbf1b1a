"""Progress lines for long loops: done/total, rate, ETA; to stderr and a log file."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from datetime import timedelta
from pathlib import Path

from genil.infra.store import cannot_write

Log = Callable[[str], None]


def make_log(log_file: Path | None = None, quiet: bool = False) -> Log:
    """A logger that prints to stderr (unless quiet) and appends to ``log_file``."""

    def log(message: str) -> None:
        line = f"[{time.strftime('%H:%M:%S')}] {message}"
        if not quiet:
            print(line, file=sys.stderr, flush=True)
        if log_file is not None:
            try:
                log_file.parent.mkdir(parents=True, exist_ok=True)
                with open(log_file, "a") as handle:
                    handle.write(line + "\n")
            except OSError as error:
                raise cannot_write(log_file, error.strerror or str(error)) from None

    return log


class Progress:
    """Reports ``what: done/total (pct), rate unit/s[, env steps/s], ETA`` at most every ``every_s`` seconds."""

    def __init__(self, what: str, total: int, log: Log, unit: str = "steps", every_s: float = 5.0,
                 steps_per_unit: int | None = None):
        self.what, self.total, self.log, self.unit, self.every_s = what, total, log, unit, every_s
        self.steps_per_unit = steps_per_unit
        self.start = self.last = time.perf_counter()

    def update(self, done: int, force: bool = False) -> None:
        now = time.perf_counter()
        if not force and now - self.last < self.every_s:
            return
        self.last = now
        elapsed = max(now - self.start, 1e-9)
        rate = done / elapsed
        eta = timedelta(seconds=round((self.total - done) / rate)) if rate > 0 else "?"
        pct = 100.0 * done / max(self.total, 1)
        speed = f"{rate:,.0f}" if rate >= 100 else f"{rate:.2g}"
        steps = f", {rate * self.steps_per_unit:,.0f} env steps/s" if self.steps_per_unit else ""
        self.log(f"{self.what}: {done}/{self.total} {self.unit} ({pct:.0f}%), {speed} {self.unit}/s{steps}, ETA {eta}")
