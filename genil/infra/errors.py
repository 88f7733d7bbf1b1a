"""User-facing errors: each names the bad input and the fix.

The CLI turns a :class:`GenilError` into one line on stderr and exit status 2,
never a traceback; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import difflib
from collections.abc import Sequence


class GenilError(Exception):
    """An error caused by user input (a file, a flag, a config value)."""


class ConfigError(GenilError, ValueError):
    """A configuration field is out of range or malformed."""


class DataError(GenilError, ValueError):
    """A demo file or trajectory is malformed, truncated or inconsistent."""


def require(condition: bool, field: str, message: str) -> None:
    """Raise :class:`ConfigError` naming ``field`` unless ``condition`` holds.

    ``message`` says what the value must be, e.g. ``"must be >= 1, got 0"``.
    """
    if not condition:
        raise ConfigError(f"{field} {message}")


def unknown_name(kind: str, name: str, known: Sequence[str]) -> str:
    """``unknown <kind> 'x' (did you mean 'y'?); choose one of: ...``: the one wording for a bad name."""
    close = difflib.get_close_matches(name, known, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return f"unknown {kind} {name!r}{hint}; choose one of: {', '.join(known)}"

def check_unique(flag: str, values: Sequence) -> None:
    """Refuse a flag that lists a value twice: the same cell twice would run twice, at once with --jobs."""
    repeated = sorted({v for v in values if list(values).count(v) > 1}, key=str)
    if repeated:
        raise GenilError(f"{flag} lists {', '.join(map(str, repeated))} more than once; give each once")
