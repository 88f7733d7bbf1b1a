"""Where a result came from: code version and hardware on every tidy row, the environment beside every run.

Every tidy run row names its code version and its hardware (:data:`HARDWARE_COLUMNS`): the CPU
model, the torch build (``torch.__version__``, e.g. ``2.5.1+cpu``) and the device torch computed on.
Rows of tables written before these columns existed read as :data:`UNRECORDED`. Demonstrators and PPO
are not bit-for-bit reproducible across CPUs, so :func:`mixed_hardware` names the cells of a view
that mix rows of different hardware.
"""

from __future__ import annotations

import platform
import subprocess
import sys
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import pandas as pd

PACKAGES = ("torch", "stable-baselines3", "gymnasium", "ale-py", "mujoco", "numpy", "optuna", "pandas", "scipy")


CODE_PATHS = ("genil", "baselines", "ablations", "paper_figures", "pyproject.toml")
"""The checkout's paths that make up the code; changes elsewhere (results tables, docs, tests) leave it clean."""


def code_version(root: Path | None = None) -> str:
    """The git commit of the checkout at ``root`` (default: this package's), ``+dirty`` when a tracked file under
    :data:`CODE_PATHS` has local changes, else the package version.

    Writing rows into a tracked results table is not a code change, so the rows of a long run stay clean."""
    root = Path(__file__).resolve().parents[2] if root is None else Path(root)  # genil/infra/provenance.py
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short=10", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no", "--", *CODE_PATHS],
            capture_output=True, text=True,
        ).stdout.strip()
        return commit + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        try:
            return metadata.version("genil-bench")
        except metadata.PackageNotFoundError:
            return "unknown"


HARDWARE_COLUMNS = ("cpu_model", "torch_build", "device")
UNRECORDED = "unrecorded"
"""The hardware value of rows written before the hardware columns existed."""


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what :mod:`platform` knows, else ``unknown``."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and ":" in line:
                return " ".join(line.split(":", 1)[1].split())
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def torch_build() -> str:
    """``torch.__version__`` (its ``+cpu``/``+cuXXX`` local tag says the build), plus the CUDA version where untagged."""
    import torch

    version = torch.__version__
    if "+" in version:
        return version
    return f"{version} (CUDA {torch.version.cuda})" if torch.version.cuda else f"{version} (no CUDA)"


def hardware(device: str) -> dict[str, str]:
    """The :data:`HARDWARE_COLUMNS` of rows computed on ``device`` (``cpu`` or ``cuda``) on this machine."""
    from genil.infra.devices import describe_device

    return {"cpu_model": cpu_model(), "torch_build": torch_build(), "device": describe_device(device)}


def mixed_hardware(rows: pd.DataFrame, cell: Sequence[str] = ("task", "method")) -> list[str]:
    """One warning per ``cell`` of ``rows`` whose rows come from more than one hardware (:data:`HARDWARE_COLUMNS`).

    Rows lacking the columns count as :data:`UNRECORDED`. Empty when every cell is of one hardware.
    """
    if rows.empty:
        return []
    stamps = rows.assign(**{c: rows[c].fillna(UNRECORDED) if c in rows else UNRECORDED for c in HARDWARE_COLUMNS})
    warnings = []
    for key, group in stamps.groupby(list(cell), sort=True):
        kinds = group[list(HARDWARE_COLUMNS)].drop_duplicates()
        if len(kinds) > 1:
            listed = "; ".join(" / ".join(map(str, k)) for k in kinds.sort_values(list(HARDWARE_COLUMNS)).itertuples(index=False))
            name = "/".join(map(str, key if isinstance(key, tuple) else (key,)))
            warnings.append(f"warning: {name} mixes rows from {len(kinds)} hardware setups (CPU / torch / device: "
                            f"{listed}); demonstrators and PPO do not reproduce bit for bit across them, so its units "
                            "are not all of one machine")
    return warnings


def environment_info(device: str = "cpu") -> dict[str, Any]:
    """What ``environment.json`` records beside a run computed on ``device``."""
    import torch

    versions = {}
    for package in PACKAGES:
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = None
    return {
        "python": sys.version,
        "platform": platform.platform(),
        "torch_threads": torch.get_num_threads(),
        "hardware": hardware(device),
        "packages": versions,
        "code_version": code_version(),
    }


def record_run(directory: Path, record: dict[str, Any], device: str, command: str = "") -> None:
    """Beside a run computed on ``device``: ``config.json`` (``record`` plus the device, requested and used, and
    the :func:`hardware`), ``environment.json`` (:func:`environment_info`) and, when given, ``command.txt``."""
    from genil.infra.devices import device_setting
    from genil.infra.store import write_json, write_text

    write_json(directory / "config.json", {**record, "device": {"setting": device_setting(), "used": device},
                                           "hardware": hardware(device)})
    write_json(directory / "environment.json", environment_info(device))
    if command:
        write_text(directory / "command.txt", command + "\n")
