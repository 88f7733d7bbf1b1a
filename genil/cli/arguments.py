"""Command-line arguments shared by every entry point, declared once.

``python -m genil``, the ablations and ``python -m paper_figures`` take the
same ``--preset``, ``--results-dir``, ``--cache-dir``, ``--torch-threads`` and
``--quiet``. Names with a fixed set of values (preset, task, method, stage)
are checked while parsing by :func:`one_of`, which works like argparse's
``choices=`` but words the error like every other one (``unknown task
'walker' (did you mean ...); choose one of: ...``); :class:`Parser` turns any
usage error into one ``error:`` line and exit status 2. Light on purpose:
parsing arguments imports neither torch nor gymnasium.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable, Sequence
from pathlib import Path

from genil.configuration.presets import PRESETS
from genil.core.tasks import TASKS
from genil.infra.devices import DEVICE_VARIABLE, DEVICES
from genil.infra.errors import GenilError, unknown_name
from genil.infra.store import DEFAULT_RESULTS
from genil.methods.registry import REGISTRY
from genil.runs import STAGES


class UsageError(GenilError):
    """A command line argparse rejects (a missing, unknown or malformed argument)."""


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors raise :class:`UsageError` (one ``error:`` line, exit 2)."""

    def error(self, message: str):  # noqa: D102 - argparse's hook
        raise UsageError(message)


def one_of(kind: str, known: Callable[[], Sequence[str]]) -> Callable[[str], str]:
    """An argparse ``type=`` that accepts only ``known()`` names (read when parsing, so late registrations count)."""

    def check(name: str) -> str:
        if name not in known():
            raise argparse.ArgumentTypeError(unknown_name(kind, name, known()))
        return name

    check.__name__ = kind  # argparse names the type in some messages
    return check


def whole_number(kind: str, low: int, high: int = 2**63 - 1) -> Callable[[str], int]:
    """An argparse ``type=`` for an integer in ``low..high`` (ASCII digits only: ``٣`` or ``1_000`` are refused)."""

    def check(text: str) -> int:
        stripped = text.strip()
        digits = stripped[1:] if stripped[:1] in "+-" else stripped
        if not (digits.isascii() and digits.isdigit()):
            raise argparse.ArgumentTypeError(f"{kind} must be an integer, got {text!r}")
        value = int(stripped)
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{kind} must be an integer in {low}..{high}, got {text}")
        return value

    check.__name__ = kind
    return check


#: A demonstrator seed as the commands take it (``run --demo-seed`` refuses a negative one the same way).
DEMONSTRATOR_SEED = whole_number("a demonstrator seed", 0)
#: A run seed: an integer the tables' int64 columns hold.
RUN_SEED = whole_number("a seed", 0)


CACHE_VARIABLE = "GENIL_CACHE_DIR"


def default_cache() -> Path:
    """``$GENIL_CACHE_DIR`` (a leading ``~`` expanded), else ``~/.cache/genil-bench``; refused when set but empty
    (it would cache into the current directory)."""
    value = os.environ.get(CACHE_VARIABLE)
    if value is None:
        return Path.home() / ".cache" / "genil-bench"
    if not value.strip():
        raise UsageError(f"${CACHE_VARIABLE} is set but empty; unset it (default ~/.cache/genil-bench) or set it "
                         "to a directory")
    return Path(value).expanduser()


def _listing(names: Sequence[str], help: str) -> str:
    return " | ".join(names) + (f"; {help}" if help else "")


def add_preset(parser: argparse.ArgumentParser, default: str = "smoke") -> None:
    parser.add_argument("--preset", default=default, type=one_of("preset", lambda: PRESETS),
                        help=f"{' | '.join(PRESETS)} (default: {default})")


def add_results_dir(parser: argparse.ArgumentParser, default: Path | None = DEFAULT_RESULTS,
                    help: str = "tidy results tables (default: results/)") -> None:
    parser.add_argument("--results-dir", type=Path, default=default, help=help)


def add_cache_dir(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help="demonstrators, demos, run directories (default: $GENIL_CACHE_DIR or ~/.cache/genil-bench)")


def add_torch_threads(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--torch-threads", type=whole_number("--torch-threads", 1, 1024), default=1,
                        help="torch threads per process (default: 1)")


def add_quiet(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def add_device(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default=None, type=one_of("device", lambda: DEVICES),
                        help=f"{' | '.join(DEVICES)}: where torch computes (reward learning, PPO, BC); auto is cuda "
                             f"where torch sees a GPU (default: ${DEVICE_VARIABLE}, else auto)")


def add_overrides(parser: argparse.ArgumentParser,
                  help: str = "override one config field, e.g. --set genetic.crossover_step=5 (repeatable)") -> None:
    """``--set SECTION.FIELD=VALUE`` (repeatable) into ``args.overrides``."""
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE", help=help)


def add_run_options(parser: argparse.ArgumentParser, preset: str = "smoke") -> None:
    """What every command that runs something takes: preset, results and cache dirs, torch threads, quiet."""
    add_preset(parser, preset)
    add_results_dir(parser)
    add_cache_dir(parser)
    add_torch_threads(parser)
    add_quiet(parser)


def add_tasks(parser: argparse.ArgumentParser, flag: str = "--tasks", help: str = "", **kwargs) -> None:
    """``--task`` (one) or ``--tasks`` (several), checked against the known tasks."""
    if flag == "--tasks":
        kwargs.setdefault("nargs", "+")
    parser.add_argument(flag, type=one_of("task", lambda: list(TASKS)), help=_listing(list(TASKS), help), **kwargs)


def add_methods(parser: argparse.ArgumentParser, flag: str = "--methods", help: str = "", **kwargs) -> None:
    """``--method`` (one) or ``--methods`` (several) of the registry."""
    if flag == "--methods":
        kwargs.setdefault("nargs", "+")
    parser.add_argument(flag, type=one_of("method", lambda: list(REGISTRY)),
                        help=_listing(list(REGISTRY), help), **kwargs)


def add_stage(parser: argparse.ArgumentParser, default: str) -> None:
    parser.add_argument("--stage", default=default, type=one_of("stage", lambda: STAGES),
                        help=f"{' | '.join(STAGES)} (default: {default})")


def add_launcher(parser: argparse.ArgumentParser) -> None:
    """``--launcher``, ``--workers`` and the SLURM job's settings (see :mod:`genil.runs.launcher`)."""
    parser.add_argument("--launcher", choices=("local", "slurm"), default=None,
                        help="submit --workers workers on --storage through submitit: `slurm` as one job array, "
                             "`local` as subprocesses here, waited for (default: this process is the one worker)")
    parser.add_argument("--workers", type=whole_number("--workers", 1, 10_000), default=2,
                        help="workers --launcher submits (default: 2)")
    parser.add_argument("--slurm-partition", default=None, help="the SLURM partition the workers queue on")
    parser.add_argument("--slurm-time", type=whole_number("--slurm-time", 1, 60 * 24 * 30), default=60,
                        help="each worker's time limit in minutes (default: 60); a cell a worker leaves unfinished "
                             "goes back to the study")
    parser.add_argument("--launch-dir", type=Path, default=None,
                        help="submitit's job files and logs (default: <cache>/submitit; on a cluster, a shared folder)")
