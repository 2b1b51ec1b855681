"""``mpdopt solve FILE``: validate, compile, optimise, write the results folder."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from .. import api
from ..console import (EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, Progress, err,
                       error_boundary, summary_table)
from ..errors import ProblemError
from ..report.animation import plan_animation
from ..report.summary import write_summary
from ..spec import load_problem


def results_folder(problem, out: Path | None) -> Path:
    """``--out``, else ``[output] dir``, else ``results/<name>``."""
    if out is not None:
        return Path(out)
    if problem.output.dir:
        return Path(problem.output.dir)
    return Path("results") / problem.name


def run_solve(file: Path, *, out: Path | None = None, overrides: list[str] | None = None,
              method: str | None = None, max_iter: int | None = None,
              backend: str | None = None, init: Path | None = None, quiet: bool = False,
              as_json: bool = False, figures: bool = True) -> int:
    """Everything ``mpdopt solve`` does; returns the exit code."""
    t0 = time.perf_counter()
    problem = load_problem(file, overrides or [])
    if method is not None:
        problem.solver.method = _check_choice(method, ("auto", "ddp", "lbfgs", "cg", "sd", "newton-cg"),
                                              "--method")
    load_s = time.perf_counter() - t0
    folder = results_folder(problem, out)
    warm = api.read_results(init) if init is not None else None
    progress = Progress(enabled=not quiet)
    progress.note(f"compiling {problem.name} ...")
    prep = api.prepare(problem, backend=backend)
    if not isinstance(problem.output.animation, bool):
        # A mistake in the animation table is bad input: report it before solving.
        plan_animation(problem.output.animation, list(problem.states),
                       prep.compiled.symbolic.parameters, file=problem.source)
    cold = getattr(prep.backend, "cold", None)
    progress.note(f"compiled in {prep.compile_s:.2f} s ({prep.backend.name} backend"
                  + ("" if cold is None else (", new code" if cold else ", cached")) + ")")
    with progress:
        result = api.solve(prep, max_iter=max_iter, init=warm, callback=progress,
                           timings={"load_s": load_s, "compile_s": prep.compile_s})
    interrupted = result.status == 3 and "interrupt" in result.message
    t_write = time.perf_counter()
    api.write_results(result, folder, figures=figures)
    result.timings["write_s"] = time.perf_counter() - t_write
    result.wall_time_s = time.perf_counter() - t0
    # The summary gets the final timings (written after the folder itself).
    write_summary(result, folder / "summary.json")
    if as_json:
        print((folder / "summary.json").read_text(), end="")
    elif not quiet:
        err.print(summary_table(result, folder))
    if interrupted:
        return EXIT_INTERRUPTED
    return EXIT_OK if result.success else EXIT_FAILED


def _check_choice(value: str, choices: tuple[str, ...], option: str) -> str:
    if value not in choices:
        raise ProblemError(f"unknown value '{value}'; choose one of: {', '.join(choices)}",
                           path=option)
    return value


def solve_command(file: Path, out: Path | None, overrides: list[str], method: str | None,
                  max_iter: int | None, backend: str | None, init: Path | None,
                  quiet: bool, as_json: bool) -> None:
    with error_boundary(as_json=as_json):
        code = run_solve(file, out=out, overrides=overrides, method=method,
                         max_iter=max_iter, backend=backend, init=init, quiet=quiet,
                         as_json=as_json)
    raise typer.Exit(code)
