"""The command-line checks the scripts share (a module the scripts import, not a script).

Every script checks each of its inputs before it does any work and reports a bad one the way
argparse reports its own usage errors: the usage line, then ``<script>: error: <message>`` on
stderr, exit status 2, no traceback; the message names the flag, the value given and what is
allowed. The ``type=`` functions here run inside ``parse_args`` (argparse puts
``argument --flag:`` before their message); the checks that need more than one value (a file's
contents, flags together) run right after it and report through ``parser.error``, or through
``usage_error`` in a ``main`` that returns its exit status.

The scripts import this module as their sibling (``sys.path`` starts with ``scripts/`` when one
runs; the scripts that are loaded from a file by the tests put it there themselves). It
imports nothing of the package, so the scripts that need only the core keep working without
the ``rl`` extra; the checks of training options (``--env-config``, ``--variants``, the
environment's settings) are ``fmpc_shield.agents.cli``'s.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

__all__ = [
    "InputError",
    "finite_float",
    "input_file",
    "nonnegative_float",
    "nonnegative_int",
    "output_dir",
    "output_file",
    "positive_int",
    "read_json",
    "usage_error",
]


class InputError(ValueError):
    """A user input that breaks its rule; the message names the value and what is allowed."""


def _integer(text: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        value = None
    if value is None or value < low:
        raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An integer ``>= 1``."""
    return _integer(text, 1)


def nonnegative_int(text: str) -> int:
    """An integer ``>= 0`` (a seed, a step count that may be zero)."""
    return _integer(text, 0)


def _number(text: str, rule: str, low: float = -math.inf) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= low):
        raise argparse.ArgumentTypeError(f"must be {rule}, got {text!r}")
    return value


def finite_float(text: str) -> float:
    """A finite number (no ``nan``, no ``inf``)."""
    return _number(text, "a finite number")


def nonnegative_float(text: str) -> float:
    """A finite number ``>= 0``."""
    return _number(text, "a finite number >= 0", 0.0)


def _writable(text: str, start: Path) -> None:
    """Raise unless ``start``'s nearest existing ancestor (itself included) is a writable
    directory, so that what ``text`` names can be made there."""
    ancestor = start
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise argparse.ArgumentTypeError(
            f"{text!r} cannot be made: {str(ancestor)!r} is a file, not a directory"
        )
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(
            f"{text!r} cannot be written: the directory {str(ancestor)!r} is not writable"
        )


def output_dir(text: str) -> Path:
    """An output directory: an existing directory, or a path that can be made (its nearest
    existing ancestor a writable directory). Nothing is created here."""
    if not text:
        raise argparse.ArgumentTypeError("must be a non-empty path")
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(
            f"{text!r} is a file; give a directory (an existing one, or one to make)"
        )
    _writable(text, path)
    return path


def output_file(*suffixes: str) -> Callable[[str], Path]:
    """An output file's check: not a directory, its folder an existing or makeable one, its
    name ending in one of ``suffixes`` (any, when none are given)."""

    def check(text: str) -> Path:
        if not text:
            raise argparse.ArgumentTypeError("must be a non-empty path")
        path = Path(text)
        if path.is_dir():
            raise argparse.ArgumentTypeError(f"{text!r} is a directory; give a file path")
        if suffixes and path.suffix.lower() not in suffixes:
            raise argparse.ArgumentTypeError(
                f"{text!r} must end in {' or '.join(suffixes)} (the file it writes)"
            )
        _writable(text, path.parent)
        return path

    return check


def input_file(text: str) -> Path:
    """An existing file."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory; give a file")
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"no such file: {text!r}")
    return path


def read_json(path: Path, what: str, keys: Iterable[str] = ()) -> Any:
    """The JSON in ``path`` (``what`` it should be, for the message); with ``keys``, an object
    that has them. ``InputError`` naming the path otherwise."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(f"{what} {str(path)!r} does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{what} {str(path)!r} is not a readable JSON file ({exc})") from None
    keys = tuple(keys)
    if keys and not isinstance(data, dict):
        raise InputError(f"{what} {str(path)!r} must hold a JSON object, not {type(data).__name__}")
    missing = [k for k in keys if k not in data]
    if missing:
        raise InputError(f"{what} {str(path)!r} lacks the keys {missing} (it needs {list(keys)})")
    return data


def usage_error(parser: argparse.ArgumentParser, message: str) -> int:
    """Report ``message`` as ``parser.error`` does (usage, ``prog: error: ...`` on stderr) and
    return the exit status 2, for a ``main`` that returns its status instead of exiting."""
    parser.print_usage(sys.stderr)
    print(f"{parser.prog}: error: {message}", file=sys.stderr)
    return 2
