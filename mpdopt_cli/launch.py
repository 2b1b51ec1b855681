"""The ``mpdopt`` console script: start the command line, Ctrl-C included.

Importing the command line loads typer and the commands' declarations only;
each command then imports the module that does its work (numpy, sympy and,
to solve, numba and matplotlib: seconds), under :func:`loading`.  A Ctrl-C in
either moment arrives before the commands' error boundary exists: this entry
point and :func:`loading` own them, so an interrupt at any time is one line
and exit 130, never a traceback.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager

EXIT_INTERRUPTED = 130


def interrupted() -> None:
    """Report an interrupt before any command's error boundary: one line, exit 130."""
    print("mpdopt: interrupted", file=sys.stderr)
    sys.exit(EXIT_INTERRUPTED)


@contextmanager
def loading() -> Iterator[None]:
    """Where a command imports the modules of its work: a Ctrl-C is :func:`interrupted`.

    The import is most of a command's start (numba, matplotlib): an interrupt
    during it is one line and exit 130, as at any other moment (typer itself
    would exit 130 silently).
    """
    try:
        yield
    except KeyboardInterrupt:
        interrupted()


def main() -> None:
    """Run the ``mpdopt`` command line (the console script's entry point)."""
    try:
        from .cli import app
        app()
    except KeyboardInterrupt:
        interrupted()


if __name__ == "__main__":  # pragma: no cover - `python -m mpdopt_cli.launch`
    main()
