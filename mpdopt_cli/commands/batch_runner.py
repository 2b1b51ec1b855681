"""Running the solves of ``mpdopt batch``: one run, and the executors that spread them.

A run never raises: :func:`run_one` turns every outcome (converged, not
converged, bad input, a crash) into one record, so one bad file cannot stop a
batch.  The executors (in this process, a local process pool, a Dask cluster)
call ``on_done(record)`` as each run finishes and return the records in the
order of the runs.
"""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from ..console import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK
from ..errors import ProblemError, SolverError

#: Every status a run can end with.
STATUSES = ("converged", "not-converged", "failed", "bad-input", "error", "interrupted")

#: Inside a worker of the local process pool (set by its initializer): the
#: batch's stop event, set by the batch when it is interrupted, and whether
#: Ctrl-C may stop a solve (not when the batch itself ignores it, as under nohup).
_STOP = None
_INTERRUPTIBLE = False


@dataclass(frozen=True)
class RunSpec:
    """One solve of a batch.

    Attributes
    ----------
    file : str
        The problem file as the user named it (for the records).
    name : str
        The run's name, also the name of its results folder.
    folder : str
        The results folder as shown in the records (``DIR/name``).
    path, folder_abs : str
        Absolute paths of the file and the folder: workers may run in another
        working directory (a Dask worker usually does).
    overrides : tuple of str
        ``KEY=VALUE`` strings, ``--set`` ones first, then the swept values.
    sweep : dict
        The swept ``KEY -> VALUE`` text of this run (empty without sweeps).
    """

    file: str
    name: str
    folder: str
    path: str
    folder_abs: str
    overrides: tuple[str, ...] = ()
    sweep: dict[str, str] = field(default_factory=dict)

    @property
    def stem(self) -> str:
        return Path(self.file).stem


@dataclass(frozen=True)
class RunOptions:
    """Options shared by every run (those of ``mpdopt solve``)."""

    method: str | None = None
    max_iter: int | None = None
    backend: str | None = None
    figures: bool = True


def new_record(spec: RunSpec, status: str, message: str = "", *, cost: float | None = None,
               iterations: int | None = None, wall_time_s: float = 0.0,
               exit_code: int | None = None) -> dict[str, Any]:
    """The record of one run, as batch.json holds it."""
    return {"file": spec.file, "name": spec.name, "status": status, "cost": cost,
            "iterations": iterations, "wall_time_s": wall_time_s, "folder": spec.folder,
            "message": message, "exit_code": exit_code, "sweep": dict(spec.sweep)}


def run_one(spec: RunSpec, options: RunOptions) -> dict[str, Any]:
    """Solve one run of the batch; never raises.

    Parameters
    ----------
    spec : RunSpec
    options : RunOptions

    Returns
    -------
    dict
        The run's record (see :func:`new_record`); ``status`` is one of
        :data:`STATUSES`.
    """
    # Imported here so that a worker pays for the solver stack only once it runs.
    from .solve import run_solve

    t0 = time.perf_counter()
    old_handler = None
    if _STOP is not None and _STOP.is_set():  # queued before the interrupt, taken after it
        return _not_started(spec)
    if _INTERRUPTIBLE:
        # Idle pool workers ignore Ctrl-C; a running solve stops gracefully.
        old_handler = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        code = run_solve(Path(spec.path), out=Path(spec.folder_abs),
                         overrides=list(spec.overrides), method=options.method,
                         max_iter=options.max_iter, backend=options.backend,
                         quiet=True, figures=options.figures)
    except ProblemError as exc:
        if exc.file == spec.path:  # name the file as the user did
            exc = ProblemError(exc.message, file=spec.file, path=exc.path, hint=exc.hint)
        return new_record(spec, "bad-input", str(exc), wall_time_s=_since(t0), exit_code=2)
    except SolverError as exc:
        return new_record(spec, "failed", str(exc), wall_time_s=_since(t0), exit_code=1)
    except KeyboardInterrupt:
        return new_record(spec, "interrupted", "interrupted", wall_time_s=_since(t0),
                          exit_code=EXIT_INTERRUPTED)
    except Exception as exc:  # noqa: BLE001 - one crash must not end the batch
        return new_record(spec, "error", f"{type(exc).__name__}: {exc}",
                          wall_time_s=_since(t0), exit_code=1)
    finally:
        if old_handler is not None:
            signal.signal(signal.SIGINT, old_handler)
    summary = _read_summary(Path(spec.folder_abs))
    if code == EXIT_OK:
        status = "converged"
    elif code == EXIT_INTERRUPTED:
        status = "interrupted"
    elif code == EXIT_FAILED:
        # summary.json's status: 1 iteration limit, 2 solver failure.
        status = "not-converged" if summary.get("status") == 1 else "failed"
    else:
        status = "error"
    message = summary.get("message") or ("" if status != "error" else f"exit code {code}")
    return new_record(spec, status, message, cost=summary.get("cost"),
                      iterations=summary.get("iterations"), wall_time_s=_since(t0),
                      exit_code=code)


def _since(t0: float) -> float:
    return time.perf_counter() - t0


def _read_summary(folder: Path) -> dict[str, Any]:
    try:
        return json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError):
        return {}


OnDone = Callable[[dict[str, Any]], None]


def run_serial(specs: Sequence[RunSpec], options: RunOptions,
               on_done: OnDone) -> list[dict[str, Any]]:
    """Run one after the other in this process; stop at an interrupt."""
    records: list[dict[str, Any]] = []
    for spec in specs:
        record = run_one(spec, options)
        records.append(record)
        on_done(record)
        if record["status"] == "interrupted":
            break
    return records + [_not_started(s) for s in specs[len(records):]]


def _init_worker(stop, interruptible: bool) -> None:
    global _STOP, _INTERRUPTIBLE
    _STOP, _INTERRUPTIBLE = stop, interruptible
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_local(specs: Sequence[RunSpec], options: RunOptions, jobs: int,
              on_done: OnDone) -> list[dict[str, Any]]:
    """Run over ``jobs`` local processes.

    Workers are spawned, not forked: a fork of a process that has loaded
    numba's threading layer is not safe.
    """
    if jobs <= 1 or len(specs) <= 1:
        return run_serial(specs, options, on_done)
    context = get_context("spawn")
    stop = context.Event()
    interruptible = signal.getsignal(signal.SIGINT) is not signal.SIG_IGN

    def cancel() -> None:
        stop.set()
        for future in futures:
            future.cancel()

    with ProcessPoolExecutor(max_workers=min(jobs, len(specs)), mp_context=context,
                             initializer=_init_worker, initargs=(stop, interruptible)) as pool:
        futures = {pool.submit(run_one, spec, options): k for k, spec in enumerate(specs)}
        return _collect(specs, futures, as_completed, on_done, cancel=cancel)


def run_lockstep(specs: Sequence[RunSpec], options: RunOptions, on_done: OnDone, *,
                 width: int = 64) -> list[dict[str, Any]]:
    """Run in threads of this process, the runs of one model in lock-step.

    With the numpy reference backend, runs that share a model (a ``--sweep``
    over parameters or initial states) batch their sweeps: one sweep per
    round evaluates every such run's trial point
    (:mod:`~mpdopt_cli.backends.lockstep`), for about the cost of one.  Each
    run's optimiser is unchanged, so its result is what it would be alone.
    """
    from concurrent.futures import ThreadPoolExecutor

    from ..backends import lockstep
    with lockstep.session() as session, \
            ThreadPoolExecutor(max_workers=max(1, min(width, len(specs)))) as pool:
        futures = {pool.submit(run_one, spec, options): k for k, spec in enumerate(specs)}

        def cancel() -> None:
            session.stop()  # the running solves end at their next sweep
            for future in futures:
                future.cancel()

        return _collect(specs, futures, as_completed, on_done, cancel=cancel)


def run_dask(specs: Sequence[RunSpec], options: RunOptions, address: str,
             on_done: OnDone) -> list[dict[str, Any]]:
    """Run on an existing Dask cluster (the scheduler at ``address``).

    Every worker must see the problem files and ``DIR`` at the same absolute
    paths (a shared file system) and have mpdopt installed.
    """
    dask = import_dask()
    try:
        client = dask.Client(address, timeout="20s")
    except (OSError, ValueError) as exc:
        raise ProblemError(f"cannot reach the Dask scheduler at '{address}': {exc}",
                           path="--dask") from exc
    try:
        futures = client.map(run_one, list(specs), options=options, pure=False)
        index = {f: k for k, f in enumerate(futures)}
        return _collect(specs, index, dask.as_completed, on_done,
                        cancel=lambda: client.cancel(futures))
    finally:
        client.close()


def import_dask():
    """``dask.distributed``, or a ProblemError saying how to install it."""
    try:
        import dask.distributed
    except ImportError as exc:
        raise ProblemError("--dask needs Dask, which is not installed",
                           path="--dask", hint="pip install 'mpdopt[dask]'") from exc
    return dask.distributed


def _collect(specs: Sequence[RunSpec], futures: dict[Any, int], completed, on_done: OnDone,
             cancel: Callable[[], Any]) -> list[dict[str, Any]]:
    """Gather the records as the futures finish; Ctrl-C cancels those not started."""
    records: list[dict[str, Any] | None] = [None] * len(specs)

    def take(future: Future) -> None:
        k = futures[future]
        try:
            record = future.result()
        except Exception as exc:  # noqa: BLE001 - a lost worker is a failed run
            record = new_record(specs[k], "error", f"{type(exc).__name__}: {exc}",
                                exit_code=1)
        records[k] = record
        on_done(record)

    try:
        for future in completed(list(futures)):
            take(future)
    except KeyboardInterrupt:
        cancel()
        # The running solves were interrupted too: they end soon, with results.
        for future in futures:
            if records[futures[future]] is None and not future.cancelled():
                take(future)
    return [r if r is not None else _not_started(specs[k]) for k, r in enumerate(records)]


def _not_started(spec: RunSpec) -> dict[str, Any]:
    return new_record(spec, "interrupted", "not started: the batch was interrupted",
                      exit_code=EXIT_INTERRUPTED)


def default_jobs() -> int:
    """The number of CPUs this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1
