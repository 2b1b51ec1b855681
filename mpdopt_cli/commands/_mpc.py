"""The work of ``mpdopt mpc FILE``: the problem as a controller against its simulated plant.

Exit codes (docs/format.md §8): 0 the loop ran to its end, 1 the
plant blew up or a sample's solve failed (results written), 2 bad input,
130 interrupted (the partial loop written).  The command and its options are
in :mod:`.mpc`, which imports this module when the command runs.
"""

from __future__ import annotations

import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from .. import api
from ..console import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, err, plain, printable
from ..errors import ProblemError
from ..mpc import run_mpc
from ..spec import load_problem
from ..spec.mpc import check_mpc
from ._solve import results_folder

#: Local processes of ``--runs`` (the loops are independent).
RUN_WORKERS = 2


class SampleProgress:
    """A live bar over the samples on a terminal, plain lines when piped."""

    def __init__(self, enabled: bool = True, every: float = 1.0) -> None:
        self.enabled = enabled
        self.live = enabled and err.is_terminal
        self.every = every
        self._last = 0.0
        self._bar = None
        self._task = None

    def note(self, text: str) -> None:
        if self.enabled:
            err.print(printable(text, newlines=True), markup=False, highlight=False)

    def __enter__(self) -> "SampleProgress":
        if self.live:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn
            self._bar = Progress(TextColumn("samples"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("{task.description}"), console=err,
                                 transient=True)
            self._bar.__enter__()
            self._task = self._bar.add_task("", total=None)
        return self

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.__exit__(*exc)
            self._bar = None

    def __call__(self, done: int, total: int, t: float, solve_s: float, nit: int,
                 converged: bool) -> None:
        if not self.enabled:
            return
        line = (f"t = {t:8.4f} s  solve {solve_s * 1e3:8.2f} ms  {nit:4d} iterations"
                + ("" if converged else "  (not converged)"))
        if self._bar is not None:
            self._bar.update(self._task, completed=done, total=total, description=line)
            return
        now = time.perf_counter()
        if done <= 1 or done == total or now - self._last >= self.every:
            self._last = now
            print(f"sample {done:5d}/{total}  {line}", file=sys.stderr, flush=True)


def _run_seed(file: str, overrides: list[str], seed: int, backend: str | None,
              max_iter: int | None):
    """One loop of ``--runs`` in a worker process (or on a Dask worker)."""
    problem = load_problem(file, overrides)
    result = run_mpc(problem, backend=backend, seed=seed, max_iter=max_iter)
    result.problem_spec = None  # the record and figures need the numbers only
    return result


def _runs(file: Path, overrides: list[str], seeds: list[int], backend: str | None,
          max_iter: int | None, dask: str | None, progress: SampleProgress) -> list:
    """Every seed's loop, in local processes or on a Dask cluster."""
    args = [(str(Path(file).absolute()), list(overrides), s, backend, max_iter) for s in seeds]
    if dask is not None:
        from .batch_runner import connect
        client = connect(dask)[1]
        try:
            futures = [client.submit(_run_seed, *a, pure=False) for a in args]
            try:
                return _gather(futures, seeds, progress, lambda f: f.result())
            except KeyboardInterrupt:
                client.cancel(futures)
                raise
        finally:
            client.close()
    # spawned, not forked: a fork of a process with threads (numba's) may deadlock
    with ProcessPoolExecutor(max_workers=min(RUN_WORKERS, len(seeds)),
                             mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(_run_seed, *a) for a in args]
        try:
            return _gather(futures, seeds, progress, lambda f: f.result())
        except KeyboardInterrupt:
            for f in futures:
                f.cancel()
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def _gather(futures, seeds, progress: SampleProgress, get) -> list:
    out = []
    for k, (f, seed) in enumerate(zip(futures, seeds)):
        res = get(f)
        out.append(res)
        progress.note(f"run {k + 1}/{len(seeds)} (seed {seed}): closed-loop J = "
                      f"{res.closed_loop_cost:.6e}, open-loop J = {res.open_loop_cost:.6e}"
                      + ("" if res.success else f"; {res.message}"))
    return out


def run_mpc_command(file: Path, *, out: Path | None = None, overrides: list[str] | None = None,
                    max_iter: int | None = None, backend: str | None = None,
                    runs: int | None = None, dask: str | None = None, quiet: bool = False,
                    as_json: bool = False, figures: bool = True) -> int:
    """Everything ``mpdopt mpc`` does; returns the exit code."""
    from ..mpc.report import SUMMARY_NAME, run_record, write_mpc_results
    from ..report.animation import plan_animation
    t0 = time.perf_counter()
    overrides = list(overrides or [])
    problem = load_problem(file, overrides)
    mpc = check_mpc(problem)
    if runs is not None and runs < 1:
        raise ProblemError(f"must be at least 1, got {runs}", path="--runs")
    if dask is not None and runs is None:
        raise ProblemError("needs --runs N (the loops it distributes)", path="--dask")
    if max_iter is not None and max_iter < 0:
        raise ProblemError(f"must be >= 0, got {max_iter}", path="--max-iter")
    load_s = time.perf_counter() - t0
    folder = results_folder(problem, out)
    progress = SampleProgress(enabled=not quiet)
    progress.note(f"compiling {problem.name} ...")
    prep = api.prepare(problem, backend=backend, repeated=True)  # a loop: compiled kernels
    if not isinstance(problem.output.animation, bool):
        plan_animation(problem.output.animation, list(problem.states),
                       prep.compiled.symbolic.parameters, file=problem.source)
    progress.note(f"compiled in {prep.compile_s:.2f} s ({prep.backend.name} backend); "
                  f"{mpc.mode} horizon, Ts = {mpc.sample_time:g} s")
    records = None
    with progress:
        result = run_mpc(problem, prep=prep, max_iter=max_iter, progress=progress,
                         timings={"load_s": load_s, "compile_s": prep.compile_s})
    if runs is not None and runs > 1 and result.status != 3:
        seed = result.seed
        try:
            others = _runs(file, overrides, list(range(seed + 1, seed + runs)), backend,
                           max_iter, dask, progress)
        except KeyboardInterrupt:
            result.status, result.success = 3, False
            result.message += "; the --runs were interrupted"
            others = []
        records = [run_record(r) for r in [result, *others]]
    elif runs is not None:
        records = [run_record(result)]
    write_mpc_results(result, folder, figures=figures, runs=records, started=t0,
                      on_warning=lambda text: progress.note(f"warning: {text}"))
    if as_json:
        print((folder / SUMMARY_NAME).read_text(), end="")
    elif not quiet:
        err.print(mpc_table(result, folder, records))
    if result.status == 3:
        return EXIT_INTERRUPTED
    if records is not None and any(r["status"] != 0 for r in records):
        return EXIT_FAILED
    return EXIT_OK if result.status == 0 else EXIT_FAILED


def mpc_table(result, folder, records: list[dict[str, Any]] | None = None):
    """The short table printed at the end of a loop."""
    from rich.table import Table
    table = Table(title=plain(f"mpdopt mpc: {result.problem}"), show_header=False, box=None)
    table.add_column(style="bold")
    table.add_column()
    open_j = result.open_loop_cost
    rows = [("closed-loop J", f"{result.closed_loop_cost:.10e}"),
            ("open-loop J", "-" if open_j is None else f"{open_j:.10e} (first plan replayed)")]
    for r in result.final_residuals:
        cl, ol = r["closed_loop"], r["open_loop"]
        rows.append((f"  |f| {r['phase']}", f"closed {_fmt(cl)}, open {_fmt(ol)}"))
    if result.constraint_violation is not None:
        rows.append(("constraint violation", f"closed {_fmt(result.constraint_violation)}, "
                     f"open {_fmt(result.open_loop_constraint_violation)} (on the plant)"))
        for c in result.constraints or []:
            rows.append((f"  {c['name']} ({c['phase']})",
                         f"closed {_fmt(c['max_violation'])}, open {_fmt(c['open_loop'])}"))
        unmet = int(result.samples - sum(bool(c) for c in result.converged))
        if unmet:
            rows.append(("  samples not converged", str(unmet)))
    if result.switch_times:  # the plant's own switch times (a guard's, or the plan's)
        opened = result.open_loop_switch_times
        rows.append(("plant switches", ", ".join(
            f"{t:.6g} s ({kind})" for t, kind in zip(result.switch_times,
                                                     result.switch_kinds or []))
            + ("" if not opened else
               "; replay " + ", ".join(f"{t:.6g} s" for t in opened))))
    stats = result.solve_time_stats()
    if stats["median"] is not None:
        rows.append(("solve per sample", f"median {stats['median'] * 1e3:.3g} ms, p95 "
                     f"{stats['p95'] * 1e3:.3g} ms, max {stats['max'] * 1e3:.3g} ms; "
                     f"real-time factor {stats['median'] / result.sample_time:.3g}"))
    first_nit = int(result.iterations[0]) if result.samples else 0
    rows += [("first plan", f"{result.first_solve_s:.3g} s, {first_nit} iterations"),
             ("samples", f"{result.samples} (Ts = {result.sample_time:g} s), "
                         f"{result.deadline_misses} deadline misses, {result.failures} failures"),
             ("wall time", f"{result.wall_time_s:.2f} s (compile "
                           f"{result.timings.get('compile_s', 0):.2f} s)"),
             ("method", f"{result.method} ({result.backend}), plant {result.integrator}"),
             ("status", ("ran to the end: " if result.status == 0 else "NOT complete: ")
              + result.message)]
    if records is not None and len(records) > 1:
        import numpy as np
        J = np.array([np.nan if r["closed_loop_cost"] is None else r["closed_loop_cost"]
                      for r in records], float)
        rows.append(("runs", f"{len(records)}: closed-loop J median {np.nanmedian(J):.6e}, "
                             f"min {np.nanmin(J):.6e}, max {np.nanmax(J):.6e}"))
    rows.append(("results", str(folder)))
    for label, value in rows:
        table.add_row(plain(label), plain(value))
    return table


def _fmt(value) -> str:
    return "-" if value is None else f"{value:.3e}"

