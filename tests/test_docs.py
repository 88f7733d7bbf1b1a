"""The documentation site (``mkdocs.yml``, ``docs/``) builds, and every command it and README.md show parses.

The manual lives in ``docs/`` (README.md is the front door). The site must build in MkDocs' strict mode (a
warning, e.g. a page missing from the nav or a broken link, fails), and every ``python -m genil``,
``python -m ablations.<name>`` and ``python -m paper_figures`` command in a fenced code block of README.md or
``docs/*.md`` must parse against the real command line: a renamed or dropped flag is a documentation error.
Commands are only parsed, never run.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from genil.cli.arguments import UsageError

ROOT = Path(__file__).resolve().parent.parent
DOCUMENTS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PROGRAMS = re.compile(r"^(genil|paper_figures|ablations\.\w+)$")
SEPARATORS = {";", "&", "&&", "|", "||"}
PLAUSIBLE = {"URL": "sqlite:///x.db", "N": "2"}
"""Values for the shell variables the docs' commands use outside a ``for`` loop (a loop's variable takes each of
its values)."""
MIN_COMMANDS = 60


def test_the_site_builds_in_strict_mode(tmp_path):
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}  # Material's end-of-life banner, not a build warning
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(tmp_path / "site")],
                          cwd=ROOT, capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, f"mkdocs build --strict failed:\n{done.stderr}"
    assert (tmp_path / "site" / "index.html").is_file()


def fenced_blocks(text: str) -> list[list[str]]:
    """The lines of every fenced code block of a Markdown ``text`` (fences indented in list items included)."""
    blocks, current = [], None
    for line in text.splitlines():
        if line.strip().startswith("```"):
            if current is None:
                current = []
            else:
                blocks.append(current)
                current = None
        elif current is not None:
            current.append(line)
    return blocks


def logical_lines(lines: list[str]) -> list[str]:
    """``lines`` with each line ending in ``\\`` joined to the next."""
    joined, pending = [], ""
    for line in lines:
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
        else:
            joined.append(pending + line)
            pending = ""
    return joined + ([pending] if pending else [])


def expand(line: str) -> list[str]:
    """One logical line as the shell lines it stands for: command substitutions ``$(python -m ...)`` become lines
    of their own (and a plausible value in place), ``$(seq A B)`` the numbers, known variables a plausible value,
    and optional syntax ``[--flag value]`` both with and without its parts."""
    lines = []
    for inner in re.findall(r"\$\((python -m [^)]*)\)", line):
        lines.append(inner)
    line = re.sub(r"\$\(python -m [^)]*\)", PLAUSIBLE["URL"], line)
    for name, value in PLAUSIBLE.items():
        line = re.sub(rf"\$\{{?{name}\}}?(?!\w)", value, line)
    line = re.sub(r"\$\(seq (\d+) (\d+)\)", lambda m: " ".join(map(str, range(int(m[1]), int(m[2]) + 1))), line)
    if re.search(r"\[--[^\]]*\]", line):
        lines += [re.sub(r"\[(--[^\]]*)\]", r"\1", line), re.sub(r"\s*\[--[^\]]*\]", "", line)]
    else:
        lines.append(line)
    return lines


def tokens(line: str) -> list[str] | None:
    """Shell words of ``line`` (comments dropped, ``; & && |`` as words of their own), or None where it is not
    shell (e.g. the prose of a layout block)."""
    lexer = shlex.shlex(line, posix=True, punctuation_chars=";&|")
    lexer.whitespace_split, lexer.commenters = True, "#"
    try:
        return list(lexer)
    except ValueError:
        return None


def simple_commands(words: list[str], env: dict[str, str]) -> list[list[str]]:
    """The simple commands of a block's ``words`` (lines separated by ``;``), each ``for VAR in ...; do ...; done``
    body once per value with ``$VAR`` substituted; leading ``NAME=value`` assignments dropped."""
    found: list[list[str]] = []

    def run(i: int, env: dict[str, str]) -> int:
        while i < len(words):
            word = words[i]
            if word in SEPARATORS:
                i += 1
            elif word == "done":
                return i + 1
            elif word == "for":
                var, values, j = words[i + 1], [], i + 3
                assert words[i + 2] == "in", words[i:i + 3]
                while words[j] not in SEPARATORS:
                    values.append(words[j])
                    j += 1
                assert words[j + 1] == "do", words[i:j + 2]
                end = j + 2
                for value in values:
                    end = run(j + 2, {**env, var: value})
                i = end
            else:
                j, command = i, []
                while j < len(words) and words[j] not in SEPARATORS:
                    command.append(re.sub(r"\$\{?(\w+)\}?", lambda m: env.get(m[1], m[0]), words[j]))
                    j += 1
                while command and re.match(r"^\w+=", command[0]):
                    command.pop(0)
                if command:
                    found.append(command)
                i = j
        return i

    run(0, env)
    return found


def documented_commands() -> list[tuple[str, str, list[str]]]:
    """(document, program, argv) of every ``python -m <program> ...`` in the fenced code blocks."""
    commands = []
    for path in DOCUMENTS:
        for block in fenced_blocks(path.read_text()):
            words: list[str] = []
            for line in logical_lines(block):
                for shell in expand(line):
                    parsed = tokens(shell)
                    if parsed is None:
                        assert not re.search(r"python -m (genil|paper_figures|ablations\.)", shell), (
                            f"{path.name}: a command line that is not shell: {shell}")
                        continue
                    words += [*parsed, ";"]
            for command in simple_commands(words, {}):
                if len(command) >= 3 and command[:2] == ["python", "-m"] and PROGRAMS.match(command[2]):
                    commands.append((path.relative_to(ROOT).as_posix(), command[2], command[3:]))
    return commands


class _Parsed(Exception):
    """Raised after a module's own ``parse_args`` succeeded, so that its ``main`` goes no further."""


def parse(program: str, argv: list[str]) -> None:
    """Parse ``argv`` with ``program``'s real parser (its ``build_parser``), running nothing."""
    argv = list(argv)
    if program == "genil":
        from genil.cli import build_parser
    elif program == "paper_figures":
        from paper_figures.__main__ import build_parser
    elif program == "ablations.sweep":
        from ablations.sweep.cli import build_parser

        if argv and argv[0] in ("run", "summary"):  # as ablations.sweep.cli.main reads its mode
            argv.pop(0)
    else:
        module = importlib.import_module(program)
        if not hasattr(module, "build_parser"):  # a module that builds its parser in main: stop right after parsing
            original = argparse.ArgumentParser.parse_args

            def parse_then_stop(self, args=None, namespace=None):
                original(self, args, namespace)
                raise _Parsed

            with pytest.MonkeyPatch.context() as patch:
                patch.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
                try:
                    module.main(argv)
                except _Parsed:
                    return
            raise AssertionError(f"{program}.main did not parse its arguments")
        build_parser = module.build_parser
    build_parser().parse_args(argv)


def test_every_documented_command_parses(capsys):
    commands = documented_commands()
    placeholders = [c for c in commands if any(re.search(r"<[^>]*>|^\.\.\.$|\$", a) for a in c[2])]
    assert not placeholders, f"commands with placeholders or unknown shell variables: {placeholders}"
    assert len(commands) >= MIN_COMMANDS, f"only {len(commands)} commands found in {[p.name for p in DOCUMENTS]}"
    failures = []
    for document, program, argv in commands:
        try:
            parse(program, argv)
        except (SystemExit, UsageError) as error:
            failures.append(f"{document}: python -m {program} {shlex.join(argv)}\n    {error} "
                            f"{capsys.readouterr().err.strip()}")
    assert not failures, "documented commands that do not parse:\n" + "\n".join(failures)
    assert {program for _, program, _ in commands} >= {"genil", "paper_figures", "ablations.sweep",
                                                        "ablations.crossover_size"}
