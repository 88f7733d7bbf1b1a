"""Workers on a scheduler: N copies of one worker function submitted as a job array through ``submitit``.

``python -m genil grid ... --storage URL --launcher slurm --workers N`` submits N grid workers as one SLURM job
array (``--slurm-partition``, ``--slurm-time`` minutes, ``--torch-threads`` CPUs each); each pulls cells from the study on
``URL`` until none is left, exactly as a worker started by hand does (:func:`genil.runs.grid.run_grid_distributed`).
``--launcher local`` takes the same submission path with submitit's local executor (the workers are subprocesses of
this machine) and waits for them; ``slurm`` prints the array's job id and returns, and the jobs run on. The
``--launch-dir`` (default ``<cache>/submitit``) keeps each job's pickled call, result and logs; on a cluster it must be
on a filesystem the compute nodes share, as must the cache and the results directory.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from genil.infra.errors import GenilError

LAUNCHERS = ("local", "slurm")


@dataclass(frozen=True)
class Launch:
    """How to submit ``workers`` copies of a worker: ``launcher`` (one of :data:`LAUNCHERS`), ``folder`` for
    submitit's files, and on SLURM the ``partition``, the time limit ``minutes`` and ``cpus`` per worker."""

    launcher: str
    workers: int
    folder: Path
    partition: str | None = None
    minutes: int = 60
    cpus: int = 1

    def __post_init__(self) -> None:
        if self.launcher not in LAUNCHERS:
            raise GenilError(f"--launcher {self.launcher!r} is not one of {', '.join(LAUNCHERS)}")
        if self.launcher == "slurm" and not self.partition:
            raise GenilError("--launcher slurm needs --slurm-partition NAME (the partition the workers queue on)")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> Launch:
        """The launch the flags of :func:`genil.cli.arguments.add_launcher` ask for (``--launch-dir``
        defaults to ``<cache>/submitit``; a worker gets ``--torch-threads`` CPUs)."""
        folder = args.launch_dir or Path(args.cache_dir) / "submitit"
        return cls(args.launcher, args.workers, folder, args.slurm_partition, args.slurm_time, args.torch_threads)


def _executor(launch: Launch):
    try:
        import submitit
    except ImportError:
        raise GenilError("--launcher needs submitit: pip install 'genil-bench[slurm]' (or pip install submitit)") from None
    executor = submitit.AutoExecutor(folder=str(Path(launch.folder) / "%j"), cluster=launch.launcher)
    parameters: dict[str, Any] = {"name": "genil-worker", "timeout_min": launch.minutes, "cpus_per_task": launch.cpus}
    if launch.launcher == "slurm":
        parameters.update(slurm_partition=launch.partition, slurm_array_parallelism=launch.workers)
    executor.update_parameters(**parameters)
    return executor


def launch_workers(worker: Callable[..., int], arguments: Sequence[Any], launch: Launch,
                   log: Callable[[str], Any]) -> list[int] | None:
    """Submit ``launch.workers`` calls ``worker(*arguments)`` as one job array; the local launcher waits and returns
    each worker's result (a grid worker: the cells it ran; a sweep worker: its exit status), the SLURM launcher
    returns None once the array is queued."""
    executor = _executor(launch)
    jobs = executor.map_array(worker, *[[argument] * launch.workers for argument in arguments])
    ids = ", ".join(str(job.job_id) for job in jobs)
    log(f"submitted {len(jobs)} workers ({launch.launcher}): jobs {ids}; logs in {launch.folder}")
    if launch.launcher == "slurm":
        return None
    done = []
    for job in jobs:
        try:
            done.append(int(job.result()))
        except Exception as error:  # noqa: BLE001 - submitit wraps the worker's own error with the end of its log
            raise GenilError(f"worker job {job.job_id} failed: {str(error).strip().splitlines()[-1]} (its logs: "
                             f"{job.paths.stdout}, {job.paths.stderr})") from None
    return done
