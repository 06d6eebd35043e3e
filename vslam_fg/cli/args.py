"""The argument grammar's pieces shared by the sub-commands of ``vslam-fg``.

Value types that check as they parse (positive, finite, in range), the one-line-error
:class:`Parser`, the options every writing command shares, and :func:`lazy`, which imports
:mod:`vslam_fg.cli.commands` only when a command runs (so that ``vslam-fg --help`` stays fast).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from typing import NoReturn

CommandFn = Callable[[argparse.Namespace], int]


class UsageError(Exception):
    """A command-line argument is wrong (raised by the parser, shown as one line)."""


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line and exit status 2."""

    def error(self, message: str) -> NoReturn:
        """Raise the argument error as one line (the caller prints it)."""
        raise UsageError(f"{self.prog}: error: {message.splitlines()[0]}")


def _number(
    kind: str, *, low: float | None, low_open: bool, integer: bool
) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            v = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}")
        if low is not None and (v <= low if low_open else v < low):
            raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}")
        return v

    parse.__name__ = kind
    return parse


positive = _number("a positive number", low=0.0, low_open=True, integer=False)
positive_int = _number("a positive integer", low=0, low_open=True, integer=True)
nonneg_int = _number("an integer >= 0", low=0, low_open=False, integer=True)
any_int = _number("an integer", low=None, low_open=False, integer=True)
nonneg = _number("a number >= 0", low=0.0, low_open=False, integer=False)
finite = _number("a finite number", low=None, low_open=False, integer=False)


def probability(text: str) -> float:
    """Parse a probability in [0, 1)."""
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and 0.0 <= v < 1.0):
        raise argparse.ArgumentTypeError(f"expected a probability in [0, 1), got {text!r}")
    return v


def board_size(text: str) -> tuple[int, int]:
    """Parse a checkerboard size ``COLSxROWS`` (inner corners, each at least 2)."""
    parts = text.lower().split("x")
    try:
        cols, rows = (int(v) for v in parts)
    except ValueError:
        cols = rows = 0
    if len(parts) != 2 or cols < 2 or rows < 2:
        raise argparse.ArgumentTypeError(
            f"expected COLSxROWS inner corners (e.g. 9x6), got {text!r}"
        )
    return cols, rows


def add_common(p: argparse.ArgumentParser, *, out_default: str) -> None:
    p.add_argument(
        "--seed",
        type=nonneg_int,
        default=None,
        help="random seed (default: the scenario or config one)",
    )
    p.add_argument("--out", default=out_default, help=f"output folder (default: {out_default})")
    p.add_argument(
        "--no-progress", action="store_true", help="do not draw progress bars (for logs)"
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="replace the output of an earlier vslam-fg run (never other files)",
    )


def lazy(name: str) -> CommandFn:
    """Return a command function that imports :mod:`vslam_fg.cli.commands` only when run."""

    def run(args: argparse.Namespace) -> int:
        from vslam_fg.cli import commands

        fn: CommandFn = getattr(commands, name)
        return fn(args)

    return run
