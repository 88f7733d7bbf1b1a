"""``python -m genil config``: every field of a resolved config, what ``--set section.field=value`` can change.

One row per field, nested sections flattened (``policy.ppo.n_steps``): its
type and bounds (the wording of the error a bad value gets), the dataclass
default, the value the preset gives this task, and a one-line meaning read
from the source: the field's trailing comment (or a comment line above it), else the clause of its class
docstring that names it in double backticks, else ``—``.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import re
import textwrap
import typing
from dataclasses import dataclass
from functools import cache
from typing import Any

from genil.configuration.config import ExperimentConfig
from genil.infra.checks import describe_kind

MEANING_CHARACTERS = 110
"""A meaning longer than this is cut at a word and ends in an ellipsis."""


@dataclass(frozen=True)
class FieldRow:
    """One settable field: ``name`` as ``--set`` takes it, ``kind`` its type and bounds, ``default`` the
    dataclass's value, ``value`` the resolved config's, ``meaning`` one line."""

    name: str
    kind: str
    default: str
    value: str
    meaning: str


def _text(value: Any) -> str:
    if isinstance(value, tuple):
        return ",".join(map(str, value))
    return "None" if value is None else str(value).lower() if isinstance(value, bool) else str(value)


def _one_line(text: str) -> str:
    text = " ".join(text.split())
    if len(text) <= MEANING_CHARACTERS:
        return text
    return text[:MEANING_CHARACTERS].rsplit(" ", 1)[0] + " …"


def _clause(sentence: str, name: str) -> str:
    """The ``;``-separated clause of ``sentence`` that names ``name`` (with what follows it until its brackets close)."""
    clauses = sentence.split("; ")
    start = next(i for i, clause in enumerate(clauses) if f"``{name}``" in clause)
    text = clauses[start]
    for clause in clauses[start + 1:]:
        if text.count("(") <= text.count(")"):
            break
        text += "; " + clause
    return text.replace("``", "")


@cache
def field_meanings(cls: type) -> dict[str, str]:
    """``field -> one line`` for the fields of dataclass ``cls`` (see the module docstring); ``""`` where the
    source says nothing about a field."""
    lines = textwrap.dedent(inspect.getsource(cls)).splitlines()
    body = ast.parse("\n".join(lines)).body[0]
    sentences = re.split(r"(?<=\.)\s+", " ".join((inspect.getdoc(cls) or "").split()))
    meanings = {}
    for node in getattr(body, "body", []):
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        name = node.target.id
        line, above = lines[node.end_lineno - 1], lines[node.lineno - 2].strip()
        comment = line.split("  # ", 1)[1] if "  # " in line else above[2:] if above.startswith("# ") else ""
        named = next((s for s in sentences if f"``{name}``" in s), "")
        meanings[name] = _one_line(comment or (_clause(named, name) if named else ""))
    return meanings


def _rows(prefix: str, section: Any) -> list[FieldRow]:
    cls = type(section)
    hints, meanings = typing.get_type_hints(cls), field_meanings(cls)
    rows = []
    for item in dataclasses.fields(section):
        value, name = getattr(section, item.name), f"{prefix}.{item.name}"
        if dataclasses.is_dataclass(value):
            rows += _rows(name, value)
            continue
        default = item.default_factory() if item.default_factory is not dataclasses.MISSING else item.default
        rows.append(FieldRow(name, describe_kind(hints[item.name], item.metadata), _text(default), _text(value),
                             meanings.get(item.name, "")))
    return rows


def field_rows(config: ExperimentConfig) -> list[FieldRow]:
    """Every field of every section of ``config``, the core's first, in declaration order."""
    return [row for name, section in config.sections().items() for row in _rows(name, section)]


def config_table(config: ExperimentConfig) -> str:
    """:func:`field_rows` as a Markdown table, with the preset and task it was resolved for."""
    header = ["field (`--set`)", "type", "default", f"`{config.preset}` on {config.task}", "meaning"]
    body = [[f"`{r.name}`", r.kind, f"`{r.default}`", f"`{r.value}`" + (" *" if r.value != r.default else ""),
             r.meaning or "—"] for r in field_rows(config)]
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    lines += ["| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |" for row in body]
    return "\n".join([f"Config of preset `{config.preset}` on `{config.task}` (* : the preset changes the default); "
                      "change a field with `--set section.field=value`.", "", *lines])
