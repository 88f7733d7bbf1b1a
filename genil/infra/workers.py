"""The grid's local worker processes: a forkserver pool whose workers unwind a cell on SIGINT, end when the grid
process ends (however: each watches it), and report their pids, so SIGTERM to the grid stops them too."""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

from genil.infra.errors import GenilError

_IN_CALL = False
"""In a worker process: whether it is running a cell (an interrupt then unwinds it) or waiting for one."""


def _on_interrupt(signum, frame) -> None:
    if _IN_CALL:
        raise KeyboardInterrupt
    os._exit(130)


WATCH_PARENT_SECONDS = 0.5


def _watch_parent(parent: int) -> None:
    """End this worker once the grid process ``parent`` is gone, SIGKILL included (nothing else would tell it: the
    pool's workers are children of the forkserver, not of the grid process)."""
    while True:
        time.sleep(WATCH_PARENT_SECONDS)
        try:
            os.kill(parent, 0)
        except ProcessLookupError:
            os._exit(137)
        except PermissionError:  # the pid was reused by another user's process: the grid is gone too
            os._exit(137)


def _worker_init(threads: int, parent: int, started) -> None:
    import torch

    torch.set_num_threads(threads)
    signal.signal(signal.SIGINT, _on_interrupt)
    threading.Thread(target=_watch_parent, args=(parent,), name="watch-grid-process", daemon=True).start()
    started.put(os.getpid())


class WorkerPool(ProcessPoolExecutor):
    """The grid's pool: ``jobs`` forkserver workers, ``torch_threads`` torch threads each, that end with this
    process however it ends (each watches it), unwind their cell on SIGINT and report their pids (the executor
    keeps its own to itself)."""

    def __init__(self, jobs: int, torch_threads: int):
        context = multiprocessing.get_context("forkserver")
        self.started_pids = context.SimpleQueue()
        self.worker_pids: set[int] = set()
        super().__init__(jobs, mp_context=context, initializer=_worker_init,
                         initargs=(torch_threads, os.getpid(), self.started_pids))

    def pids(self) -> set[int]:
        """The pids of the workers started so far."""
        while not self.started_pids.empty():
            self.worker_pids.add(self.started_pids.get())
        return set(self.worker_pids)

    def interrupt_workers(self) -> None:
        """SIGINT to every worker started so far (each unwinds its cell and ends)."""
        for pid in self.pids():
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGINT)


def in_worker(function: Callable, *args):
    """Run ``function(*args)`` in a pool worker; an interrupt unwinds it (its files stay whole) and ends the worker.

    A worker that went on after an interrupt would start the cells queued for it; ending it breaks the pool,
    which cancels them.
    """
    global _IN_CALL
    _IN_CALL = True
    try:
        return function(*args)
    except KeyboardInterrupt:
        os._exit(130)
    finally:
        _IN_CALL = False


@contextlib.contextmanager
def stoppable(pool: WorkerPool) -> Iterator[None]:
    """SIGTERM to this process stops the pool's workers as SIGINT to the process group does: each worker is
    interrupted (and ends), then this process raises KeyboardInterrupt. A broken pool (a worker ended) is a
    GenilError."""
    def on_term(signum, frame) -> None:
        pool.interrupt_workers()
        raise KeyboardInterrupt

    main = threading.current_thread() is threading.main_thread()  # signal handlers live in the main thread
    previous = signal.signal(signal.SIGTERM, on_term) if main else None
    try:
        yield
    except BrokenProcessPool:
        raise GenilError("a grid worker process ended before its cell did (interrupted or killed); finished "
                         "cells are kept: run the same command again to resume") from None
    finally:
        if main:
            signal.signal(signal.SIGTERM, previous)


