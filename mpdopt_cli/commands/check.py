"""``mpdopt check FILE``: the command and its options.

The work (everything ``solve`` checks before it optimises, then a summary of
what the file declares) is in :mod:`._check`, imported when the command runs:
building the command line loads typer only.
"""

from __future__ import annotations

from ..launch import loading
from .options import ProblemFile, SetOption


def check_command(file: ProblemFile, overrides: SetOption = None) -> None:
    """Validate and compile a problem file; print what it declares.

    Example: mpdopt check problems/rover-upright.toml
    """
    with loading():
        from ..console import error_boundary
        from ._check import run_check
    with error_boundary():
        run_check(file, overrides or [])


#: What :mod:`._check` offers to the code and tests that call the command's
#: work directly; it is imported on first use, so this module stays light.
_WORK = ("validate", "run_check")


def __getattr__(name: str):
    if name in _WORK:
        from . import _check
        return getattr(_check, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
