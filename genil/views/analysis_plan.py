"""The pre-specified analysis: a committed plan file (``results/<preset>/analysis.toml``), read as a typed schema.

A plan names, before the rows exist, the method, the comparisons (the other
arm and its metrics: another method, the method's own rows of another
``variant`` such as ``genetic.crossover_step=1``, or ``good_demo``, each
demonstrator's good demo: a one-sample test of the method's policy against
it, on ``normalized_score`` (the good demo scores 1) or ``return_mean`` (its
true return, from the demonstrators table)), the tasks, the demonstrators whose rows count (one list
for every task, ``demonstrators = "5-24"``, or a ``[demonstrators]`` table
with each task's own, since a demonstrator that fails the demonstrator checks
is replaced by the next seed on its task only), the
test (paired t over demonstrators, :mod:`genil.estimators.paired`), alpha, the Holm
family (``"tasks"``: across the tasks of each comparison and metric;
``"plan"``: across every test in the plan) and per metric an equivalence
margin for the TOST. ``python -m genil compare --plan PATH`` runs exactly that
and writes the report the plan names (:mod:`genil.views.plan_report`); every
other comparison is exploratory.

A plan is read once, on complete cells: a task where some but not all of its
planned demonstrators have rows of both methods is left out (named in the
notes) until the rest exist, so no verdict comes from an interim look.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

from genil.configuration.presets import PRESETS
from genil.core.tasks import TASKS
from genil.infra.errors import GenilError
from genil.methods.registry import REGISTRY
from genil.views.reports import arm_name
from genil.views.task_scale import CALIBRATED

PLAN_FILE = "analysis.toml"
GOOD_DEMO = "good_demo"
GOOD_DEMO_METRICS = ("normalized_score", "return_mean", CALIBRATED)
"""The metrics on which a method is compared with its demonstrators' good demos."""
TESTS = ("paired-t",)
FAMILIES = ("tasks", "plan")
PerTask = tuple[tuple[str, tuple[int, ...]], ...]  # ((task, (demonstrator seed, ...)), ...)
KEYS = {"name", "description", "preset", "method", "tasks", "demonstrators", "test", "alpha", "family",
        "min_demonstrators", "report", "metrics", "margins", "comparisons"}
REPORT_NAME = re.compile(r"analysis_[a-z0-9_]+\.md")
"""A report is ``analysis_<name>.md`` (its CSV beside it): in the preset folder, and never a table's or another view's
name (``runs.csv``, ``LEADERBOARD.md``, ``compare_*.md``, ...), so a plan cannot overwrite them."""
MAX_MARGIN = 1e6
"""Largest equivalence margin taken (in the metric's units); larger ones overflow the TOST's arithmetic."""


def parse_demonstrators(text: str, where: str) -> tuple[int, ...]:
    """``"0-4"`` / ``"5-24"`` / ``"0, 2, 5-9"`` as sorted demonstrator seeds; a seed named twice is an error."""
    seeds: list[int] = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        low, _, high = part.partition("-")
        try:
            first, last = int(low), int(high or low)
        except ValueError:
            raise GenilError(f"{where}: demonstrators {text!r} is not a list of seeds or ranges like \"5-24\"") from None
        if first < 0 or last < first:
            raise GenilError(f"{where}: demonstrator range {part!r} must run from a seed >= 0 upwards")
        seeds += range(first, last + 1)
    if not seeds:
        raise GenilError(f"{where}: demonstrators is empty; give seeds like \"0-4\"")
    if len(set(seeds)) < len(seeds):
        twice = sorted({s for s in seeds if seeds.count(s) > 1})
        raise GenilError(f"{where}: demonstrators {text!r} names {', '.join(map(str, twice))} more than once; "
                         "give each seed once")
    return tuple(sorted(seeds))


@dataclass(frozen=True)
class Comparison:
    """One ``[[comparisons]]`` entry: the other arm (``against``: a method or :data:`GOOD_DEMO`; ``variant``: whose
    rows) and its metrics."""

    against: str
    variant: str
    metrics: tuple[str, ...]

    @property
    def arm(self) -> str:
        return arm_name(self.against, self.variant)


@dataclass(frozen=True)
class AnalysisPlan:
    """A validated plan file; ``comparisons`` are :class:`Comparison` entries.

    ``demonstrators`` is ``((task, (seed, ...)), ...)`` in the order of ``tasks``;
    ``demonstrators_text`` is how the report states them (``"5-24"``, or
    ``"halfcheetah 5-8, 10-26; hopper 5-24"`` from a table).
    """

    path: Path
    name: str
    description: str
    preset: str
    method: str
    tasks: tuple[str, ...]
    demonstrators: PerTask
    demonstrators_text: str
    test: str
    alpha: float
    family: str
    min_demonstrators: int
    report: str
    margins: tuple[tuple[str, float], ...]
    comparisons: tuple[Comparison, ...]

    def margin(self, metric: str) -> float | None:
        return dict(self.margins).get(metric)

    def demonstrators_of(self, task: str) -> tuple[int, ...]:
        """The demonstrator seeds whose rows count on ``task`` (one of ``tasks``)."""
        return dict(self.demonstrators)[task]


def _require(ok: bool, path: Path, message: str) -> None:
    if not ok:
        raise GenilError(f"analysis plan {path}: {message}")


def _demonstrators(value: object, tasks: tuple[str, ...], path: Path) -> tuple[PerTask, str]:
    """The plan's ``demonstrators`` (a string for all tasks, or a table task -> string) per task; its report text."""
    where = f"analysis plan {path}"
    if isinstance(value, str):
        seeds = parse_demonstrators(value, where)
        return tuple((task, seeds) for task in tasks), value
    _require(isinstance(value, dict), path, f"demonstrators must be a string like \"5-24\" or a [demonstrators] table "
             f"of one such string per task, got {value!r}")
    _require(set(value) == set(tasks), path,
             f"the [demonstrators] table must name exactly the plan's tasks {list(tasks)}; missing "
             f"{sorted(set(tasks) - set(value))}, extra {sorted(set(value) - set(tasks))}: give each task one string "
             "like \"5-24\"")
    _require(all(isinstance(text, str) for text in value.values()), path,
             "every entry of the [demonstrators] table must be a string like \"5-24\"")
    per_task = tuple((task, parse_demonstrators(value[task], f"{where}, demonstrators.{task}")) for task in tasks)
    return per_task, "; ".join(f"{task} {value[task]}" for task in tasks)


def _read(path: Path) -> dict:
    """The plan file's TOML, or one error saying why it cannot be read."""
    if path.is_dir():
        raise GenilError(f"analysis plan {path} is a directory; pass the plan file (e.g. {path / PLAN_FILE})")
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise GenilError(f"analysis plan {path} does not exist; pass --plan PATH (see docs/statistics.md)") from None
    except UnicodeDecodeError as error:
        raise GenilError(f"analysis plan {path} is not UTF-8 text (byte 0x{error.object[error.start]:02x} at offset "
                         f"{error.start}); save it as UTF-8") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise GenilError(f"analysis plan {path} is not valid TOML ({error})") from None


def _text(raw: dict, key: str, path: Path, choices: tuple[str, ...] | None = None) -> str:
    """``raw[key]``: one line of text (one of ``choices`` if given)."""
    value = raw.get(key, "")
    _require(isinstance(value, str) and value.isprintable(), path,
             f"{key} must be one line of text, got {value!r}")
    if choices is not None:
        _require(value in choices, path, f"{key} must be one of {list(choices)}, got {value!r}")
    return value


def _names(value: object, key: str, path: Path, choices: tuple[str, ...] | None = None) -> tuple[str, ...]:
    """A non-empty list of distinct names (from ``choices`` if given)."""
    _require(isinstance(value, list) and all(isinstance(v, str) for v in value), path,
             f"{key} must be a list of names like [\"a\", \"b\"], got {value!r}")
    _require(bool(value), path, f"{key} is empty; name at least one")
    _require(len(set(value)) == len(value), path,
             f"{key} names {sorted({v for v in value if value.count(v) > 1})} more than once; give each once")
    if choices is not None:
        unknown = [v for v in value if v not in choices]
        _require(not unknown, path, f"{key}: unknown {unknown}; choose from {list(choices)}")
    return tuple(value)


def _margins(value: object, metrics: tuple[str, ...], path: Path) -> tuple[tuple[str, float], ...]:
    """The ``[margins]`` table: metric -> a finite number in (0, MAX_MARGIN]."""
    _require(isinstance(value, dict), path, f"margins must be a [margins] table of metric = number, got {value!r}")
    _require(set(value) <= set(metrics), path, f"margins for metrics not in metrics: {sorted(set(value) - set(metrics))}")
    for metric, margin in value.items():
        _require(isinstance(margin, int | float) and not isinstance(margin, bool)
                 and math.isfinite(margin) and 0 < margin <= MAX_MARGIN, path,
                 f"margins.{metric} must be a number in (0, {MAX_MARGIN:g}], got {margin!r}")
    return tuple((metric, float(margin)) for metric, margin in value.items())


def _comparisons(value: object, method: str, metrics: tuple[str, ...], path: Path) -> tuple[Comparison, ...]:
    """The ``[[comparisons]]``: each another arm (a registered method, optionally of a ``variant``, or the good
    demo) and some of the plan's metrics, each arm once."""
    _require(isinstance(value, list) and bool(value) and all(isinstance(e, dict) for e in value), path,
             "no [[comparisons]]; name at least one (against = \"trex\", metrics = [...])")
    comparisons = []
    for entry in value:
        _require(set(entry) in ({"against", "metrics"}, {"against", "variant", "metrics"}), path,
                 "each [[comparisons]] has 'against' and 'metrics', and may have 'variant'")
        against = _text(entry, "against", path, (*REGISTRY, GOOD_DEMO))
        variant = _text(entry, "variant", path) if "variant" in entry else "default"
        _require(bool(variant), path, "a comparison's variant is a rows' label such as \"genetic.crossover_step=1\"")
        _require(against != method or variant != "default", path,
                 f"a comparison is against another method than {method!r}, or its rows of another variant")
        _require(against != GOOD_DEMO or variant == "default", path, "the good demo has no variants")
        chosen = _names(entry["metrics"], f"the comparison with {against!r}: metrics", path)
        _require(set(chosen) <= set(metrics), path,
                 f"the comparison with {against!r} names metrics outside metrics: {sorted(set(chosen) - set(metrics))}")
        _require(against != GOOD_DEMO or set(chosen) <= set(GOOD_DEMO_METRICS), path,
                 f"the good demo is compared on {list(GOOD_DEMO_METRICS)} only, not {sorted(set(chosen) - set(GOOD_DEMO_METRICS))}")
        comparisons.append(Comparison(against, variant, chosen))
    arms = [c.arm for c in comparisons]
    _require(len(set(arms)) == len(arms), path,
             f"[[comparisons]] against {sorted({a for a in arms if arms.count(a) > 1})} more than once; "
             "give each method one comparison")
    return tuple(comparisons)


def load_plan(path: Path) -> AnalysisPlan:
    """Read and check a plan file as a typed schema; every problem is one error naming the file and the field."""
    path = Path(path)
    raw = _read(path)
    _require(not (set(raw) - KEYS), path, f"unknown key(s) {sorted(set(raw) - KEYS)}; known: {sorted(KEYS)}")
    _require(not (missing := sorted(KEYS - {"description"} - set(raw))), path, f"missing key(s) {missing}")
    name, description = _text(raw, "name", path), _text(raw, "description", path)
    preset_name, method = _text(raw, "preset", path, PRESETS), _text(raw, "method", path, tuple(REGISTRY))
    test, family = _text(raw, "test", path, TESTS), _text(raw, "family", path, FAMILIES)
    _require(isinstance(raw["alpha"], float) and 0.0 < raw["alpha"] < 1.0, path,
             f"alpha must be a number in (0, 1), got {raw['alpha']!r}")
    _require(isinstance(raw["min_demonstrators"], int) and not isinstance(raw["min_demonstrators"], bool)
             and 2 <= raw["min_demonstrators"] <= 10**6, path, "min_demonstrators must be an integer in 2..1000000")
    report = _text(raw, "report", path)
    _require(REPORT_NAME.fullmatch(report) is not None, path,
             f"report must be a file name analysis_<name>.md (lower-case letters, digits, _), got {report!r}; it is "
             "written in the preset folder beside the results table, never over a table or another view")
    tasks = _names(raw["tasks"], "tasks", path, tuple(TASKS))
    metrics = _names(raw["metrics"], "metrics", path)
    margins = _margins(raw["margins"], metrics, path)
    comparisons = _comparisons(raw["comparisons"], method, metrics, path)
    return AnalysisPlan(path, name, description, preset_name, method, tasks, *_demonstrators(raw["demonstrators"], tasks, path),
                        test, float(raw["alpha"]), family, int(raw["min_demonstrators"]), report, margins, comparisons)


def default_plan_path(results_dir: Path, preset: str) -> Path:
    return Path(results_dir) / preset / PLAN_FILE
