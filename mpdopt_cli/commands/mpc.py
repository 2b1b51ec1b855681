"""``mpdopt mpc FILE``: the command and its options.

The work (the problem run as a controller against its simulated plant) is in
:mod:`._mpc`, imported when the command runs: building the command line loads
typer only.  Exit codes: those of :mod:`._mpc`.
"""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from ..launch import loading
from .options import BACKENDS, AsJson, ProblemFile, Quiet, ResultsFolder, SetOption


def mpc_command(file: ProblemFile, overrides: SetOption = None, out: ResultsFolder = None,
                max_iter: Annotated[Optional[int], typer.Option(
                    metavar="N", help="Iterations per sample (default: [mpc] max_iter).")]
                = None,
                backend: Annotated[Optional[str], typer.Option(
                    metavar="NAME", help=f"{BACKENDS} (default: the file's, else auto).")]
                = None,
                runs: Annotated[Optional[int], typer.Option(
                    metavar="N", help="Repeat the loop with seeds seed..seed+N-1; writes "
                                      "runs.csv and runs.png.")] = None,
                dask: Annotated[Optional[str], typer.Option(
                    metavar="ADDRESS",
                    help="Run the --runs on the Dask cluster at this address.")] = None,
                quiet: Quiet = False, as_json: AsJson = False) -> None:
    """Run the problem as a model predictive controller against its simulated [mpc.plant].

    Example: mpdopt mpc problems/cartpole-mpc.toml --runs 4
    """
    with loading():
        from ..console import error_boundary
        from ._mpc import run_mpc_command
    with error_boundary(as_json=as_json):
        code = run_mpc_command(file, out=out, overrides=overrides or [], max_iter=max_iter,
                               backend=backend, runs=runs, dask=dask, quiet=quiet,
                               as_json=as_json)
    raise typer.Exit(code)


#: What :mod:`._mpc` offers to the code and tests that call the command's
#: work directly; it is imported on first use, so this module stays light.
_WORK = ("run_mpc_command", "mpc_table", "SampleProgress", "RUN_WORKERS")


def __getattr__(name: str):
    if name in _WORK:
        from . import _mpc
        return getattr(_mpc, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
