"""``python -m genil``: the commands (commands), their shared flags (arguments) and ``demos`` (demos)."""

from genil.cli.commands import build_parser, guarded, main

__all__ = ["build_parser", "guarded", "main"]
