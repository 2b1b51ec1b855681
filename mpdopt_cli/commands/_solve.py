"""The work of ``mpdopt solve FILE``: validate, compile, optimise, write the results folder.

The command and its options are in :mod:`.solve`, which imports this module
when the command runs.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from .. import api
from ..console import (EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, Progress, err,
                       summary_table)
from ..choices import BACKEND_NAMES, METHOD_NAMES, check_choice
from ..errors import MpdoptError, ProblemError
from ..report.animation import plan_animation
from ..report.csv import (CONSTRAINTS_NAME, TRAJECTORY_NAME, has_constraints,
                          write_constraints, write_trajectory)
from ..report.folder import check_results_folder
from ..report.summary import SUMMARY_NAME, write_summary
from ..spec import load_problem


def results_folder(problem, out: Path | None) -> Path:
    """``--out``, else ``[output] dir``, else ``results/<name>``; checked before any work.

    Raises
    ------
    ProblemError
        The folder may not be written or replaced
        (:func:`~mpdopt_cli.report.folder.check_results_folder`).
    """
    if out is not None:
        return check_results_folder(out, key="--out")
    if problem.output.dir:
        return check_results_folder(problem.output.dir, file=problem.source, key="output.dir")
    return check_results_folder(Path("results") / problem.name, key="results/<name>")


def _read_init(init: Path):
    """The warm start's results folder, with finite controls only."""
    warm = api.read_results(init)
    for what, values in (("controls", warm.u), ("control rates", warm.v)):
        if values is not None and not np.isfinite(values).all():
            raise ProblemError(f"{TRAJECTORY_NAME} holds non-finite {what}; a warm start "
                               "needs finite values", file=init, path="--init")
    return warm


def _save_elsewhere(result, folder: Path, error: OSError) -> MpdoptError:
    """The folder could not be written: keep the data in a temporary folder."""
    reason = error.strerror or str(error)
    try:
        spare = Path(tempfile.mkdtemp(prefix=f"mpdopt-{result.problem}-"))
        write_trajectory(result, spare / TRAJECTORY_NAME)
        if has_constraints(result):
            write_constraints(result, spare / CONSTRAINTS_NAME)
        write_summary(result, spare / SUMMARY_NAME)
    except OSError:
        return MpdoptError(f"{folder}: the results could not be written ({reason}), "
                           "nor saved in a temporary folder")
    saved = ", ".join(p.name for p in sorted(spare.iterdir()))
    return MpdoptError(f"{folder}: the results folder could not be written ({reason}); "
                       f"{saved} were saved in {spare}")


def run_solve(file: Path, *, out: Path | None = None, overrides: list[str] | None = None,
              method: str | None = None, max_iter: int | None = None,
              backend: str | None = None, init: Path | None = None, quiet: bool = False,
              as_json: bool = False, figures: bool = True, batch=None) -> int:
    """Everything ``mpdopt solve`` does; returns the exit code.

    ``batch``: the lock-step session the solve joins (``mpdopt batch
    --lockstep``; see :func:`mpdopt_cli.api.prepare`).
    """
    t0 = time.perf_counter()
    problem = load_problem(file, overrides or [])
    if method is not None:
        problem.solver.method = check_choice(method, METHOD_NAMES, "--method")
    if backend is not None:
        check_choice(backend, BACKEND_NAMES, "--backend")
    load_s = time.perf_counter() - t0
    folder = results_folder(problem, out)
    warm = _read_init(init) if init is not None else None
    progress = Progress(enabled=not quiet)
    progress.note(f"compiling {problem.name} ...")
    prep = api.prepare(problem, backend=backend, batch=batch)
    if not isinstance(problem.output.animation, bool):
        # A mistake in the animation table is bad input: report it before solving.
        plan_animation(problem.output.animation, list(problem.states),
                       prep.compiled.symbolic.parameters, file=problem.source)
    cold = prep.backend.cold  # None: a backend that compiles nothing per model
    progress.note(f"compiled in {prep.compile_s:.2f} s ({prep.backend.name} backend"
                  + ("" if cold is None else (", new code" if cold else ", cached")) + ")")
    with progress:
        result = api.solve(prep, max_iter=max_iter, init=warm, callback=progress,
                           timings={"load_s": load_s, "compile_s": prep.compile_s})
    interrupted = result.cause == "interrupted"
    try:
        api.write_results(result, folder, figures=figures, started=t0,
                          on_warning=lambda text: progress.note(f"warning: {text}"))
    except OSError as error:
        raise _save_elsewhere(result, folder, error) from error
    if prep.backend.name == "tape" and (backend or problem.solver.backend) == "auto":
        # auto ran a model not compiled yet on the tape: compile its kernels
        # now, detached, so that its next solve runs them
        from ._compile_later import start
        pid = start(file, list(overrides or []), problem.solver.method)
        if pid is not None:
            progress.note(f"compiling the numba kernels in the background for the next "
                          f"solve (pid {pid})")
    if as_json:
        print((folder / SUMMARY_NAME).read_text(), end="")
    elif not quiet:
        err.print(summary_table(result, folder))
    if interrupted:
        return EXIT_INTERRUPTED
    return EXIT_OK if result.success else EXIT_FAILED

