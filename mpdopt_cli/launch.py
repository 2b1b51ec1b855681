"""The ``mpdopt`` console script: start the command line, Ctrl-C included.

Importing the command line loads typer only; each command then imports its
own module (numpy, sympy and, to solve, numba and matplotlib: seconds).  A
Ctrl-C in either moment arrives before the commands' error boundary exists:
this entry point and :func:`interrupted` own them, so an interrupt at any
time is one line and exit 130, never a traceback.
"""

from __future__ import annotations

import sys

EXIT_INTERRUPTED = 130


def interrupted() -> None:
    """Report an interrupt before any command's error boundary: one line, exit 130."""
    print("mpdopt: interrupted", file=sys.stderr)
    sys.exit(EXIT_INTERRUPTED)


def main() -> None:
    """Run the ``mpdopt`` command line (the console script's entry point)."""
    try:
        from .cli import app
        app()
    except KeyboardInterrupt:
        interrupted()


if __name__ == "__main__":  # pragma: no cover - `python -m mpdopt_cli.launch`
    main()
