"""The package's library errors, and how the command lines turn them into exit codes.

Library code raises these (never `SystemExit`); each `main()` of a command line catches them
through `command`, prints `prog: message` on stderr and returns the exit code, so a caller that
imports the library gets an exception it can handle and a user of the command line gets one
line saying what is wrong.

- `RecorderError`: the recorder (or anything built on it) cannot do what it was asked; the
  message says why. Every error below is one.
- `UsageError`: the request names something that is not there or asks for a combination that
  cannot be (a task the suite does not have, a missing file, `--faithfulness` with pickles).
- `SetupError`: what the request needs is not installed or not found (the LIBERO stack, its
  scene assets, a BAKU checkout); the message says how to get it.
"""

from __future__ import annotations

import functools
import sys
from typing import Callable, List, Optional


class RecorderError(RuntimeError):
    """The recorder cannot do what it was asked; the message says why."""


class UsageError(RecorderError):
    """The request names something that is not there, or options that cannot go together."""


class SetupError(RecorderError):
    """Something the request needs is not installed or not found; the message says how to get it."""


EXIT_FAILED = 1
EXIT_USAGE = 2


def exit_code(e: BaseException) -> int:
    """The exit code of a command line that stopped on `e`: 2 for a bad request (as argparse
    exits on a bad flag), 1 otherwise."""
    return EXIT_USAGE if isinstance(e, UsageError) else EXIT_FAILED


def command(prog: str) -> Callable[[Callable[..., int]], Callable[..., int]]:
    """Wraps a command line's `main(argv) -> int`: a `RecorderError` raised below it is printed as
    `prog: message` on stderr and becomes its exit code (`exit_code`); anything else propagates
    with its traceback (a bug, not a bad request)."""

    def wrap(main: Callable[..., int]) -> Callable[..., int]:
        @functools.wraps(main)
        def run(argv: Optional[List[str]] = None) -> int:
            try:
                return main(argv)
            except RecorderError as e:
                print(f"{prog}: {e}", file=sys.stderr, flush=True)
                return exit_code(e)

        return run

    return wrap
