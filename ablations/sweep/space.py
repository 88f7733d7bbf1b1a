"""The sweep's search space, declared once: ranges, sampling from a trial, config overrides, ``--space``."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from genil.infra.errors import ConfigError
from genil.runs.variants import variant_label


@dataclass(frozen=True)
class Param:
    """One searched hyper-parameter: its range, scale, and the bounds any range must respect."""

    name: str
    kind: str  # "int" | "float"
    low: float
    high: float
    log: bool = False
    valid: tuple[float, float] = (-math.inf, math.inf)  # what the config accepts
    help: str = ""

    def with_range(self, low: float, high: float) -> Param:
        return Param(self.name, self.kind, low, high, self.log, self.valid, self.help)

    def describe(self) -> str:
        scale = ", log" if self.log else ""
        return f"{self.name} {self.kind} [{self.low:g}, {self.high:g}{scale}]"


PARAMETERS: dict[str, Param] = {
    p.name: p
    for p in (
        Param("n_offspring", "int", 2, 48, valid=(1, math.inf), help="K: offspring accepted by the GA (genetic.n_offspring)"),
        Param("n_ranks", "int", 2, 10, valid=(2, math.inf), help="R: rank levels (genetic.n_ranks)"),
        Param("crossover_step", "int", 1, 50, log=True, valid=(1, math.inf),
              help="longest crossover block (genetic.crossover_step)"),
        Param("p_mutation", "float", 0.0, 0.3, valid=(0.0, 1.0), help="per-block mutation rate (genetic.p_mutation)"),
        Param("p_crossover", "float", 0.5, 1.0, valid=(0.01, 1.0), help="crossover rate (genetic.p_crossover)"),
        Param("snippet_length", "int", 20, 300, log=True, valid=(1, math.inf),
              help="L: snippets of L/3..L steps (snippets.min_length / max_length)"),
    )
}
# p_crossover only changes how many GA attempts are wasted, not which offspring are kept, and the
# sensible snippet length depends on the preset's episode length: both are searched only on request.
DEFAULT_PARAMS = ("n_offspring", "n_ranks", "crossover_step", "p_mutation")
ALIASES = {"K": "n_offspring", "R": "n_ranks", "ranks": "n_ranks", "step": "crossover_step",
           "mutation": "p_mutation", "crossover": "p_crossover", "snippet": "snippet_length"}


def known_params() -> str:
    """Every parameter with its default range, and the aliases (for help texts and errors)."""
    return ", ".join(f"{p.describe()}" for p in PARAMETERS.values()) + f" (aliases: {', '.join(f'{a}={n}' for a, n in ALIASES.items())})"


def _canonical(name: str, where: str) -> str:
    name = ALIASES.get(name, name)
    if name not in PARAMETERS:
        raise ConfigError(f"{where}: unknown sweep parameter {name!r}; known: {known_params()}")
    return name


def parse_space(ranges: Sequence[str] = (), params: Sequence[str] | None = None) -> dict[str, Param]:
    """The searched parameters: ``params`` (default :data:`DEFAULT_PARAMS`) plus any named in ``ranges``.

    ``ranges`` are ``NAME=LOW:HIGH`` strings; a range may narrow or widen the
    default one but must stay inside what the config accepts. Bad input raises
    :class:`ConfigError` naming it.
    """
    names = [_canonical(n, f"--params {n}") for n in (DEFAULT_PARAMS if params is None else params)]
    space = {name: PARAMETERS[name] for name in names}
    for item in ranges:
        key, sep, bounds = item.partition("=")
        low_text, colon, high_text = bounds.partition(":")
        if not sep or not colon or not key.strip():
            raise ConfigError(f"--space {item!r} must look like NAME=LOW:HIGH, e.g. n_offspring=4:24")
        name = _canonical(key.strip(), f"--space {item}")
        param = PARAMETERS[name]
        try:
            low, high = float(low_text), float(high_text)
        except ValueError:
            raise ConfigError(f"--space {item!r}: LOW and HIGH must be numbers, got {low_text!r} and {high_text!r}") from None
        if param.kind == "int" and not (low.is_integer() and high.is_integer()):
            raise ConfigError(f"--space {item!r}: {name} is an integer parameter; give integer bounds")
        if not (math.isfinite(low) and math.isfinite(high)):
            raise ConfigError(f"--space {item!r}: bounds must be finite")
        if low > high:
            raise ConfigError(f"--space {item!r}: low {low:g} > high {high:g} for {name}; write {name}={high:g}:{low:g}")
        lo, hi = param.valid
        if low < lo or high > hi:
            raise ConfigError(f"--space {item!r}: {name} must stay within [{lo:g}, {hi:g}] ({param.help})")
        if param.log and low <= 0:
            raise ConfigError(f"--space {item!r}: {name} is searched on a log scale; LOW must be > 0")
        space[name] = param.with_range(int(low) if param.kind == "int" else low, int(high) if param.kind == "int" else high)
    return dict(sorted(space.items(), key=lambda item: list(PARAMETERS).index(item[0])))


def space_to_dict(space: dict[str, Param]) -> dict[str, list]:
    return {name: [p.kind, p.low, p.high, p.log] for name, p in space.items()}


def space_from_dict(stored: dict[str, list]) -> dict[str, Param]:
    """The inverse of :func:`space_to_dict` (a study's stored space)."""
    return {name: PARAMETERS[name].with_range(low, high) for name, (_, low, high, _) in stored.items()}


def sample_genil_params(trial, space: dict[str, Param] | None = None) -> dict[str, Any]:
    """Draw GenIL's hyper-parameters from an Optuna trial (default: the default space)."""
    space = parse_space() if space is None else space
    params: dict[str, Any] = {}
    for name, p in space.items():
        if p.kind == "int":
            params[name] = trial.suggest_int(name, int(p.low), int(p.high), log=p.log)
        else:
            params[name] = trial.suggest_float(name, float(p.low), float(p.high), log=p.log)
    return params


def params_to_overrides(params: dict[str, Any]) -> list[str]:
    """Sampled parameters -> GenIL config overrides (``section.field=value``), sorted."""
    overrides = []
    for name, value in params.items():
        name = _canonical(name, "params_to_overrides")
        if name == "snippet_length":
            length = int(value)
            overrides += [f"snippets.max_length={length}", f"snippets.min_length={max(1, length // 3)}"]
        else:
            overrides.append(f"genetic.{name}={int(value) if PARAMETERS[name].kind == 'int' else repr(float(value))}")
    return sorted(overrides)


def searched_fields(space: dict[str, Param]) -> set[str]:
    """The config fields (``section.field``) the sweep sets for ``space``: a ``--set`` must leave them alone."""
    return {o.split("=")[0] for o in params_to_overrides({name: p.low for name, p in space.items()})}


def variant_name(overrides: Sequence[str]) -> str:
    """The ``variant`` of a sweep run's rows: ``sweep:`` before the overrides' label (``default`` if none)."""
    label = variant_label(overrides)
    return label if label == "default" else f"sweep:{label}"


def format_params(params: dict[str, Any]) -> str:
    return " ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items())
