"""The ``mpdopt`` console script: start the command line, Ctrl-C included.

Importing the command line loads numpy, scipy and sympy (about a second): a
Ctrl-C in that second arrives before the commands' error boundary exists.
This entry point owns that moment, so an interrupt at any time is one line
and exit 130, never a traceback.
"""

from __future__ import annotations

import sys

EXIT_INTERRUPTED = 130


def main() -> None:
    """Run the ``mpdopt`` command line (the console script's entry point)."""
    try:
        from .cli import app
        app()
    except KeyboardInterrupt:
        print("mpdopt: interrupted", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)


if __name__ == "__main__":  # pragma: no cover - `python -m mpdopt_cli.launch`
    main()
