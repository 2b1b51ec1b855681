"""``mpdopt solve FILE``: the command and its options.

The work (validate, compile, optimise, write the results folder) is in
:mod:`._solve`, imported when the command runs: building the command line
loads typer only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from ..launch import loading
from .options import (BACKENDS, METHODS, AsJson, MaxIter, ProblemFile, Quiet, ResultsFolder,
                      SetOption)


def solve_command(file: ProblemFile, overrides: SetOption = None, out: ResultsFolder = None,
                  method: Annotated[Optional[str], typer.Option(
                      metavar="NAME",
                      help=f"{METHODS} (default: the file's [solver] method).")] = None,
                  max_iter: MaxIter = None,
                  backend: Annotated[Optional[str], typer.Option(
                      metavar="NAME", help=f"{BACKENDS} (default: the file's, else auto).")]
                  = None,
                  init: Annotated[Optional[Path], typer.Option(
                      metavar="DIR", help="Warm start from a previous results folder.")] = None,
                  quiet: Quiet = False, as_json: AsJson = False) -> None:
    """Solve a problem and write its results folder.

    Example: mpdopt solve problems/cartpole-swingup.toml --out results/cp --set phases[0].steps=200
    """
    with loading():
        from ..console import error_boundary
        from ._solve import run_solve
    with error_boundary(as_json=as_json):
        code = run_solve(file, out=out, overrides=overrides or [], method=method,
                         max_iter=max_iter, backend=backend, init=init, quiet=quiet,
                         as_json=as_json)
    raise typer.Exit(code)


#: What :mod:`._solve` offers to the code and tests that call the command's
#: work directly; it is imported on first use, so this module stays light.
_WORK = ("run_solve", "results_folder")


def __getattr__(name: str):
    if name in _WORK:
        from . import _solve
        return getattr(_solve, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
