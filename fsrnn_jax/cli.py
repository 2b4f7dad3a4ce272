"""Conventions shared by the command-line programs in ``experiments/``.

- Exit codes: 0 success, 2 bad usage (an argument is invalid: a value out of range, a path that
  does not exist, a checkpoint the run does not have), 1 failure at run time (a file's content
  is damaged or does not fit, training diverged).
- Every error is one line on stderr, ``error: <file>: <what is wrong>``, and nothing is written.
- No output path may be, contain or lie inside a file or folder the command reads
  (``check_outputs``), so a typo cannot overwrite an input.
- ``--help`` shows each option's default and keeps the description's example lines as written.

Importing this module puts the project's float32 matmul precision and deterministic-ops choice
in force (``fsrnn_jax.precision.apply``; ``FSRNN_MATMUL_PRECISION``, ``FSRNN_DETERMINISTIC_OPS``)
before any computation starts the backend; a bad value there is a usage error (exit 2).
"""
from __future__ import annotations

import argparse
import os
import shlex
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence

from fsrnn_jax import precision

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2

try:  # every command computes under the project's policy (fsrnn_jax/precision.py)
    precision.apply()
except ValueError as _e:
    sys.stderr.write(f"error: {_e}\n")
    raise SystemExit(EXIT_USAGE) from None


class UsageError(ValueError):
    """An invalid argument (exit code 2)."""


class _Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Description verbatim (example lines keep their breaks) and every default shown. An
    option without a value by default (None) says in its help what happens then; a flag's
    default is off."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (``prog: error: ...``) and exit 2."""

    def error(self, message):
        sys.stderr.write(f"{self.prog}: error: {message} (see --help)\n")
        sys.exit(EXIT_USAGE)


def parser(doc: str, prog: str | None = None) -> Parser:
    """A parser with ``doc`` (a module docstring) as its description."""
    return Parser(prog=prog, description=doc, formatter_class=_Formatter)


def check(cond: bool, message: str) -> None:
    """Raise ``UsageError(message)`` unless ``cond``."""
    if not cond:
        raise UsageError(message)


def names(text: str, allowed: Sequence[str], flag: str) -> list[str]:
    """The comma-separated names of ``flag``'s value ``text`` (empty items dropped), each one of
    ``allowed``; else a `UsageError` naming the others, or that none was given."""
    got = [n for n in text.split(",") if n]
    bad = [n for n in got if n not in allowed]
    check(bool(got) and not bad, f"{flag}: {', '.join(bad) or 'none given'}; choose from "
          f"{', '.join(allowed)}")
    return got


def _real(path: str) -> str:
    return os.path.realpath(os.path.abspath(os.fspath(path)))


def _within(path: str, folder: str) -> bool:
    return path == folder or path.startswith(folder.rstrip(os.sep) + os.sep)


def check_outputs(outputs: Mapping[str, Iterable[str]], inputs: Iterable[str]) -> None:
    """Raise ``UsageError`` if a path a command writes (``outputs``: option -> the files and
    folders it writes or replaces under that option) is one it reads (``inputs``: files and
    folders, present or not), lies inside an input folder, or holds an input (a folder it
    writes into). Paths are compared after resolving symlinks."""
    ins = [(i, _real(i)) for i in inputs]
    for flag, paths in outputs.items():
        for p in paths:
            rp = _real(p)
            for i, ri in ins:
                if rp == ri:
                    raise UsageError(f"{flag} {p} is an input of this command; choose "
                                     f"another output")
                if _within(rp, ri) or _within(ri, rp):
                    how = "lies inside" if _within(rp, ri) else "would hold"
                    raise UsageError(f"{flag} {p} {how} {i}, which this command reads; "
                                     f"choose another output")


def command_line(module: str, argv: Sequence[str] | None = None) -> str:
    """The command as a shell would take it back, for the records a run writes:
    ``python -m <module> <argv, each quoted where needed>`` (``argv``: default sys.argv[1:])."""
    args = list(sys.argv[1:] if argv is None else argv)
    return shlex.join(["python", "-m", module, *args])


def one_line(message: object) -> str:
    return " ".join(str(message).split())


def run(body: Callable[[], int | None],
        failures: Sequence[type[BaseException]] = (ValueError, OSError, FloatingPointError)
        ) -> int:
    """Call ``body()`` and map its errors to the exit-code convention, printing one line:
    ``UsageError`` -> 2, ``failures`` -> 1. Returns the exit code."""
    try:
        return body() or EXIT_OK
    except UsageError as e:
        print(f"error: {one_line(e)}", file=sys.stderr)
        return EXIT_USAGE
    except tuple(failures) as e:
        print(f"error: {one_line(e)}", file=sys.stderr)
        return EXIT_FAILURE
