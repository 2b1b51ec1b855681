"""``mpdopt batch PATH... --out DIR``: the command and its options.

The work (many problem files, or one over a grid, solved in parallel; the
tables and the JUnit report) is in :mod:`._batch`, imported when the command
runs: building the command line loads typer only.  Exit codes: those of
:func:`._batch.batch_exit_code`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from ..launch import loading
from .options import BACKENDS, METHODS, MaxIter, Quiet, SetOption


def batch_command(
        paths: Annotated[list[Path], typer.Argument(
            help="Problem files, or folders of them (*.toml, *.yaml, *.yml).",
            metavar="PATH", show_default=False)],
        out: Annotated[Path, typer.Option(
            "--out", "-o", metavar="DIR",
            help="Where the results folders, batch.csv and batch.json go.")],
        jobs: Annotated[Optional[int], typer.Option(
            "--jobs", "-j", metavar="N",
            help="Local processes (default: the number of CPUs).")] = None,
        junit: Annotated[Optional[Path], typer.Option(
            metavar="FILE", help="Also write a JUnit XML report here.")] = None,
        timeout: Annotated[Optional[float], typer.Option(
            metavar="SECONDS",
            help="Time limit of each run (default: none). A run past it is a failed "
                 "run, 'timed out after N s', and the others go on: it is stopped as "
                 "Ctrl-C would stop it (its best iterate is written) and killed 60 s "
                 "later if it has not stopped. With --backend numpy (threads) a run is "
                 "stopped at its next sweep only, so the time before its first sweep "
                 "(reading and compiling) is not limited. Not with --dask.")] = None,
        sweeps: Annotated[Optional[list[str]], typer.Option(
            "--sweep", metavar="KEY=V1,V2,...",
            help="Solve one file for each value: KEY=V1,V2,... (repeatable: "
                 "every combination).", show_default=False)] = None,
        overrides: SetOption = None,
        method: Annotated[Optional[str], typer.Option(
            metavar="NAME", help=f"{METHODS} (default: each file's).")] = None,
        max_iter: MaxIter = None,
        backend: Annotated[Optional[str], typer.Option(
            metavar="NAME", help=f"{BACKENDS} (default: each file's, else auto). With numpy "
                 "the runs go in threads of one process, those of one model in lock-step "
                 "(one batched sweep for all; --jobs has no effect).")] = None,
        figures: Annotated[bool, typer.Option(
            help="Draw the figures of every results folder.")] = True,
        dask: Annotated[Optional[str], typer.Option(
            metavar="ADDRESS",
            help="Run on the Dask cluster whose scheduler is at this address.")] = None,
        quiet: Quiet = False) -> None:
    """Solve many problem files, or one over a grid of values, in parallel.

    Example: mpdopt batch problems/ --out results/ci --junit results/ci/junit.xml
    """
    with loading():
        from ..console import error_boundary
        from ._batch import run_batch
    with error_boundary():
        code = run_batch(paths, out=out, jobs=jobs, junit=junit, sweeps=sweeps or [],
                         overrides=overrides or [], method=method, max_iter=max_iter,
                         backend=backend, figures=figures, dask=dask, quiet=quiet,
                         timeout=timeout)
    raise typer.Exit(code)


#: What :mod:`._batch` offers to the code and tests that call the command's
#: work directly; it is imported on first use, so this module stays light.
_WORK = ("collect_files", "split_values", "parse_sweeps", "safe_name", "plan_runs",
         "batch_exit_code", "write_tables", "check_outputs", "write_junit", "progress_line",
         "run_batch", "SUFFIXES", "TABLE_NAMES", "COLUMNS")


def __getattr__(name: str):
    if name in _WORK:
        from . import _batch
        return getattr(_batch, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
