"""Tidy result tables: the single source of truth for every table, figure and report.

``results/<preset>/runs.parquet`` (plus a ``runs.csv`` view) has one row per
(preset, task, method, variant, demonstrator, seed, trial, stage, metric) with
``value``, ``config_hash``, ``code_version`` and the hardware that computed it
(``cpu_model``, ``torch_build``, ``device``: see :mod:`genil.infra.provenance`).
Tables written before the demonstrator axis existed have no ``demonstrator``
column; each of their runs learned from the one demonstrator of that protocol,
seed 0, and reading fills that in. Tables (and rows) from before the hardware
columns read as ``unrecorded`` there. ``variant`` is ``"default"`` for the
preset's own config and names the overrides otherwise (ablations).
``results/<preset>/extrapolation_points.parquet`` has one row per scored
trajectory (true and predicted return), the data of Figure 3.
``results/<preset>/parameters.parquet`` holds the overridden fields of each
run with overrides as typed columns (:data:`PARAMETERS_FILE`), so views select
and group by parameter value, never by reading a label.

Writers upsert under a lock and replace the file atomically, so concurrent
runs never lose each other's rows and a killed writer leaves the previous
table intact.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from genil.infra.errors import DataError
from genil.infra.provenance import HARDWARE_COLUMNS, UNRECORDED
from genil.infra.store import locked, write_all

RUN_COLUMNS = (
    "preset", "task", "method", "variant", "demonstrator", "seed", "trial", "stage", "metric", "value", "config_hash",
    "code_version", *HARDWARE_COLUMNS,
)
RUN_KEY = ("preset", "task", "method", "variant", "demonstrator", "seed", "trial", "stage", "metric", "config_hash")
POINT_COLUMNS = (
    "preset", "task", "method", "variant", "demonstrator", "seed", "config_hash", "role", "checkpoint", "episode",
    "length", "true_return", "predicted_return", "true_norm", "predicted_norm",
)
POINT_KEY = ("preset", "task", "method", "variant", "demonstrator", "seed", "config_hash", "role", "checkpoint",
             "episode")
RUN_IDENTITY = tuple(c for c in RUN_KEY if c not in ("trial", "stage", "metric"))
"""The columns naming one run (its rows share them)."""
PARAMETERS_FILE = "parameters.parquet"
"""One row per run with overrides: :data:`RUN_IDENTITY` and one typed column per overridden field, named
``section.field`` (empty where a run did not set that field); views join it to the runs on the run identity."""
UNIT = ("demonstrator", "seed")
"""The statistical unit of every view: one (demonstrator, seed) run."""

RUNS_FILE = "runs.parquet"
POINTS_FILE = "extrapolation_points.parquet"
DEMONSTRATORS_FILE = "demonstrators.parquet"
"""One row per demo trajectory of every recorded demonstrator, written by ``python -m genil demos``."""


def table_path(results_dir: Path, preset: str, name: str = RUNS_FILE) -> Path:
    return Path(results_dir) / preset / name


def check_columns(frame: pd.DataFrame, columns: Sequence[str], source: str) -> None:
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise DataError(
            f"{source} is missing column(s) {missing}; it must have {list(columns)}. "
            "Regenerate it with `python -m genil run` (or restore it from version control)"
        )


NUMBER_COLUMNS = frozenset({
    "seed", "trial", "value", "checkpoint", "episode", "length", "true_return", "predicted_return", "true_norm",
    "predicted_norm",
})
"""Columns that must hold numbers wherever they appear (NaN allowed: e.g. a correlation of constant input)."""
WHOLE_NUMBER_COLUMNS = frozenset({"demonstrator", "seed", "trial", "checkpoint", "episode", "model"})
"""Number columns that count or name something: a fraction there (a demonstrator 0.5) is a damaged table."""
_NOT_IDENTITY = frozenset({"trial", "stage", "metric", "config_hash", "role", "checkpoint", "episode"})


def _absent_table(path: Path) -> None:
    """Refuse a table that is absent because it was lost: its CSV view is still there."""
    view = path.with_suffix(".csv")
    if path.suffix == ".parquet" and view.is_file():
        raise DataError(
            f"results table {path} is missing but its CSV view {view.name} is there, so the table was lost or moved; "
            f"restore {path.name} (from version control or a backup), or move {view.name} away to start a new "
            "table; nothing is written until then"
        )


def _check_values(frame: pd.DataFrame, columns: Sequence[str], key: Sequence[str] | None, path: Path) -> None:
    wrong = [c for c in columns if c in NUMBER_COLUMNS and c in frame.columns
             and (not pd.api.types.is_numeric_dtype(frame[c]) or pd.api.types.is_bool_dtype(frame[c]))]
    if wrong:
        examples = {c: frame[c].dropna().astype(str).head(2).tolist() for c in wrong}
        raise DataError(f"results table {path}: column(s) {wrong} must hold numbers, found e.g. {examples}; "
                        "restore the table from version control or regenerate it with `python -m genil run`")
    fractional = {c: frame[c][frame[c].notna() & (frame[c] % 1 != 0)].head(2).tolist() for c in columns
                  if c in WHOLE_NUMBER_COLUMNS and c in frame.columns and pd.api.types.is_float_dtype(frame[c])}
    if any(fractional.values()):
        examples = {c: v for c, v in fractional.items() if v}
        raise DataError(f"results table {path}: column(s) {sorted(examples)} must hold whole numbers, found e.g. "
                        f"{examples}; restore the table from version control or regenerate it with `python -m genil run`")
    if key:
        repeated = frame[frame.duplicated(list(key), keep=False)]
        if not repeated.empty:
            first = "/".join(str(repeated.iloc[0][k]) for k in key)
            raise DataError(
                f"results table {path} has {len(repeated)} rows that share a key ({', '.join(key)}; e.g. {first}); "
                "every key must appear once or the views would average copies. Restore the table from version "
                f"control, or keep one row per key (pandas: drop_duplicates(subset={list(key)}))"
            )


def _fill_hardware(frame: pd.DataFrame, columns: Sequence[str]) -> pd.DataFrame:
    """``frame`` with the hardware columns of ``columns`` it lacks or leaves empty set to ``unrecorded``."""
    for column in (c for c in HARDWARE_COLUMNS if c in columns):
        frame[column] = frame[column].astype(object).fillna(UNRECORDED).astype(str) if column in frame else UNRECORDED
    return frame


def _read_whole(path: Path) -> pd.DataFrame | None:
    """The parquet table at ``path``, or None when it is absent (and its CSV view too); a DataError if unreadable."""
    if path.exists() and not path.is_file():
        raise DataError(f"results table {path} is a directory, not a table; move it away (nothing was written)")
    if not path.exists():
        _absent_table(path)
        return None
    try:
        # One read of the whole file: a parquet reader that opens the path more than once could otherwise mix
        # two versions of a table that another process atomically replaced in between (its footer with the
        # new file's bytes).
        return pd.read_parquet(io.BytesIO(path.read_bytes()))
    except Exception as error:  # noqa: BLE001 - pyarrow raises several unrelated types
        raise DataError(f"results table {path} cannot be read ({error}); restore it or delete it to start afresh") from None


def read_table(path: Path, columns: Sequence[str] = RUN_COLUMNS, key: Sequence[str] | None = None) -> pd.DataFrame:
    """Read a tidy table; an absent file is an empty table, a malformed one a DataError.

    Malformed: not a file, unreadable, lacking a column, a number column holding
    text, or (``key`` given) a key on two rows. A parquet table that is absent
    while its CSV view exists was lost: that is a DataError too, never an empty table.
    """
    path = Path(path)
    frame = _read_whole(path)
    if frame is None:
        return pd.DataFrame({c: pd.Series(dtype=object) for c in columns})
    if "demonstrator" in columns and "demonstrator" not in frame.columns:
        frame.insert(list(columns).index("demonstrator"), "demonstrator", 0)
    frame = _fill_hardware(frame, columns)
    check_columns(frame, columns, str(path))
    _check_values(frame, columns, key, path)
    return frame


def check_one_config(table: pd.DataFrame, rows: pd.DataFrame, key: Sequence[str], path: Path) -> None:
    """Refuse ``rows`` whose run (e.g. preset/task/method/variant/seed) is stored with another ``config_hash``.

    One variant label names one configuration: rows of another config under
    the same label would be averaged with the stored ones by every view.
    """
    identity = [k for k in key if k not in _NOT_IDENTITY and k in rows.columns and k in table.columns]
    if table.empty or "config_hash" not in table.columns or not identity:
        return
    stored = table[identity + ["config_hash"]].drop_duplicates()
    incoming = rows[identity + ["config_hash"]].drop_duplicates()
    clash = incoming.merge(stored, on=identity, suffixes=("", "_stored"))
    clash = clash[clash["config_hash"] != clash["config_hash_stored"]]
    if not clash.empty:
        row = clash.iloc[0]
        run = "/".join(str(row[k]) for k in identity if k != "variant")
        raise DataError(
            f"{path} holds variant {row['variant']!r} of {run} with config hash {row['config_hash_stored']}, but this "
            f"run has config hash {row['config_hash']}: one variant label names one configuration. Give the changed "
            "configuration its own --variant (or leave --variant out to name it by its overrides); if the code changed "
            "since those rows were made, move them away or use another --results-dir"
        )


def check_results(results_dir: Path, preset: str, run: dict, others: Sequence[str] = ()) -> None:
    """Before any compute: the tables ``run``'s rows go to are readable and would take them (see ``upsert``),
    and so are the parameters table and the ``others`` (file names) it may write too."""
    probe = pd.DataFrame([run])
    for name, key, columns in ((RUNS_FILE, RUN_KEY, RUN_COLUMNS), (POINTS_FILE, POINT_KEY, POINT_COLUMNS)):
        path = table_path(results_dir, preset, name)
        check_one_config(read_table(path, columns, key), probe, key, path)
    read_parameters(table_path(results_dir, preset, PARAMETERS_FILE))
    for name in others:
        _read_whole(table_path(results_dir, preset, name))


def upsert(path: Path, rows: pd.DataFrame, key: Sequence[str], columns: Sequence[str],
           parquet_options: Mapping[str, Any] | None = None) -> pd.DataFrame:
    """Add ``rows`` to the table at ``path``, replacing rows with the same ``key``.

    Writes ``path`` (``parquet_options``: pyarrow's ``write_table`` keywords) and a
    ``.csv`` view beside it, atomically, under a lock. Columns the table has
    beyond ``columns`` are kept (empty in the new rows). Returns the new table.
    """
    rows = _fill_hardware(rows.copy(), columns)
    check_columns(rows, columns, "new rows")
    path = Path(path)
    with locked(path):
        table = read_table(path, columns, key)
        check_one_config(table, rows, key, path)
        extra = [c for c in table.columns if c not in columns]
        merged = rows[list(columns)] if table.empty else pd.concat([table[[*columns, *extra]], rows[list(columns)]],
                                                                   ignore_index=True)
        merged = merged.drop_duplicates(subset=list(key), keep="last")
        merged = merged.sort_values(list(key), kind="stable").reset_index(drop=True)
        write_all({path: lambda tmp: merged.to_parquet(tmp, index=False, **(parquet_options or {})),
                   path.with_suffix(".csv"): lambda tmp: merged.to_csv(tmp, index=False)})
    return merged


def load_runs(results_dir: Path, preset: str, *, variant: str | None = "default") -> pd.DataFrame:
    """The tidy run table of a preset (only the default variant unless told otherwise)."""
    path = table_path(results_dir, preset)
    if not path.exists() and not path.with_suffix(".csv").exists():
        raise DataError(
            f"no results for preset {preset!r} under {results_dir} (expected {path}); "
            f"run e.g. `python -m genil run --preset {preset} ...` first"
        )
    table = read_table(path, RUN_COLUMNS, RUN_KEY)
    return table if variant is None else table[table["variant"] == variant].reset_index(drop=True)


def load_points(results_dir: Path, preset: str, *, variant: str | None = "default") -> pd.DataFrame:
    path = table_path(results_dir, preset, POINTS_FILE)
    if not path.exists() and not path.with_suffix(".csv").exists():
        raise DataError(f"no extrapolation points for preset {preset!r} (expected {path}); run the extrapolation stage first")
    table = read_table(path, POINT_COLUMNS, POINT_KEY)
    return table if variant is None else table[table["variant"] == variant].reset_index(drop=True)


def describe_available(table: pd.DataFrame) -> str:
    """'task: method, method; ...' for messages about missing results."""
    if table.empty:
        return "nothing"
    groups = table.groupby("task")["method"].unique()
    return "; ".join(f"{task}: {', '.join(sorted(methods))}" for task, methods in groups.items())


def _typed(table: pd.DataFrame) -> pd.DataFrame:
    """The parameter columns of ``table`` in pandas' nullable dtypes (an int column with gaps stays int)."""
    parameters = [c for c in table.columns if c not in RUN_IDENTITY]
    return table.astype({c: table[c].convert_dtypes().dtype for c in parameters})


def read_parameters(path: Path) -> pd.DataFrame:
    """The parameters table at ``path`` (absent: an empty one), typed; malformed is a DataError."""
    path = Path(path)
    table = _read_whole(path)
    if table is None:
        return pd.DataFrame({c: pd.Series(dtype=object) for c in RUN_IDENTITY})
    check_columns(table, RUN_IDENTITY, str(path))
    return _typed(table)


def upsert_parameters(path: Path, rows: pd.DataFrame) -> pd.DataFrame:
    """Add runs' parameter rows (:data:`RUN_IDENTITY` plus their ``section.field`` columns) to the table at
    ``path``, replacing a run's earlier row; a new field becomes a new column. Atomic, under a lock, with a
    ``.csv`` view."""
    check_columns(rows, RUN_IDENTITY, "new parameter rows")
    path = Path(path)
    with locked(path):
        table = read_parameters(path)
        merged = rows if table.empty else pd.concat([table, rows], ignore_index=True)
        merged = merged.drop_duplicates(subset=list(RUN_IDENTITY), keep="last")
        fields = sorted(c for c in merged.columns if c not in RUN_IDENTITY)
        merged = _typed(merged[[*RUN_IDENTITY, *fields]].sort_values(list(RUN_IDENTITY), kind="stable")
                        .reset_index(drop=True))
        write_all({path: lambda tmp: merged.to_parquet(tmp, index=False),
                   path.with_suffix(".csv"): lambda tmp: merged.to_csv(tmp, index=False)})
    return merged


def with_parameters(rows: pd.DataFrame, parameters: pd.DataFrame) -> pd.DataFrame:
    """``rows`` (tidy rows of any table with the run identity) with their runs' parameter columns joined on
    (empty for runs without overrides)."""
    on = [c for c in RUN_IDENTITY if c in rows.columns and c in parameters.columns]
    return rows.merge(parameters, on=on, how="left", validate="many_to_one")
