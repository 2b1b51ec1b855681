"""Running the solves of ``mpdopt batch``: one run, and the executors that spread them.

A run never raises: :func:`run_one` turns every outcome (converged, not
converged, bad input, a crash) into one record, so one bad file cannot stop a
batch.  The executors (in this process, local worker processes, threads in
lock-step, a Dask cluster) call ``on_done(record)`` as each run finishes and
return the records in the order of the runs.

A per-run time limit (``timeout``) makes a run that takes longer a failed run
("timed out after N s") while the others go on:

* local processes: the worker of a run past its limit is asked to stop (the
  solve ends as at Ctrl-C and writes its best iterate); one that has not
  answered :data:`GRACE_S` seconds later is killed and replaced, so even a
  run stuck in compiled code or in the compiler cannot hold the batch;
* threads in lock-step (``--backend numpy``): a thread cannot be killed, so a
  run past its limit is stopped at its next sweep (its best iterate is
  written); time spent before its first sweep (reading and compiling the
  file) cannot be cut short there;
* Dask: not offered (a task running on a cluster worker cannot be stopped
  from here; use the cluster's own limits).
"""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from multiprocessing.connection import wait as wait_for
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

#: Seconds a worker past its run's time limit has to stop gracefully (write
#: its best iterate) before it is killed.
GRACE_S = 60.0
#: The signal that asks a worker to stop its run at the time limit.
_TIMEOUT_SIGNAL = getattr(signal, "SIGUSR1", None)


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
    #: Wall-clock seconds one run may take (None: no limit).
    timeout: float | None = None


def new_record(spec: RunSpec, status: str, message: str = "", *, cost: float | None = None,
               iterations: int | None = None, wall_time_s: float = 0.0,
               exit_code: int | None = None) -> dict[str, Any]:
    """The record of one run, as batch.json holds it."""
    return {"file": spec.file, "name": spec.name, "status": status, "cost": cost,
            "iterations": iterations, "wall_time_s": wall_time_s, "folder": spec.folder,
            "message": message, "exit_code": exit_code, "sweep": dict(spec.sweep)}


def run_one(spec: RunSpec, options: RunOptions, batch=None) -> dict[str, Any]:
    """Solve one run of the batch; never raises.

    Parameters
    ----------
    spec : RunSpec
    options : RunOptions
    batch : lockstep.Session, optional
        The lock-step session the run joins (threads of one process).

    Returns
    -------
    dict
        The run's record (see :func:`new_record`); ``status`` is one of
        :data:`STATUSES`.
    """
    # Imported here so that a worker pays for the solver stack only once it runs.
    from ._solve import run_solve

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
                         quiet=True, figures=options.figures, batch=batch)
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


def timed_out(spec: RunSpec, timeout: float, record: dict[str, Any] | None = None,
              *, how: str = "") -> dict[str, Any]:
    """The record of a run stopped at its time limit: a failed run.

    ``record`` is what the stopped run reported itself (its cost and
    iterations, when it wrote its best iterate); ``how`` says how it ended.
    """
    message = f"timed out after {timeout:g} s" + (f" ({how})" if how else "")
    base = record or {}
    return new_record(spec, "failed", message, cost=base.get("cost"),
                      iterations=base.get("iterations"),
                      wall_time_s=base.get("wall_time_s", timeout), exit_code=EXIT_FAILED)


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
    if _TIMEOUT_SIGNAL is not None:
        # The batch's "your run is past its time limit": end the solve as
        # Ctrl-C would (the best iterate is written).
        signal.signal(_TIMEOUT_SIGNAL, _raise_interrupt)


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def _worker_main(conn, stop, interruptible: bool) -> None:
    """A local worker: import the solver once, then run what the batch sends.

    It says ``"ready"`` once the imports are done, so a run's time limit
    counts the run only, then answers each ``(k, spec, options)`` with
    ``(k, record)`` until it receives None or the batch goes away.
    """
    _init_worker(stop, interruptible)
    from . import _solve  # noqa: F401 - the solver stack, before the first run
    try:
        conn.send("ready")
        while True:
            job = conn.recv()
            if job is None:
                return
            k, spec, options = job
            try:
                record = run_one(spec, options)
            except KeyboardInterrupt:  # the time-limit signal between two runs
                record = new_record(spec, "interrupted", "interrupted",
                                    exit_code=EXIT_INTERRUPTED)
            conn.send((k, record))
    except (EOFError, OSError, KeyboardInterrupt):
        return  # the batch has gone: nothing left to report to


class _Worker:
    """One local worker process and the run it holds."""

    def __init__(self, context, stop, interruptible: bool) -> None:
        self.conn, child = context.Pipe()
        self.process = context.Process(target=_worker_main, daemon=True,
                                       args=(child, stop, interruptible))
        self.process.start()
        child.close()
        self.ready = False
        self.job: int | None = None
        self.started = 0.0
        self.signalled = False

    def send(self, k: int, spec: RunSpec, options: RunOptions) -> None:
        self.conn.send((k, spec, options))
        self.job, self.started, self.signalled = k, time.monotonic(), False

    def deadline(self, limit: float) -> float:
        """When the batch acts next on this worker's run: at the limit ask it
        to stop, :data:`GRACE_S` later kill it."""
        return self.started + limit + (GRACE_S if self.signalled else 0.0)

    def ask_to_stop(self) -> None:
        if _TIMEOUT_SIGNAL is not None and self.process.is_alive():
            try:
                os.kill(self.process.pid, _TIMEOUT_SIGNAL)
            except OSError:
                pass
        self.signalled = True

    def kill(self) -> None:
        if self.process.is_alive():
            self.process.kill()
        self.process.join(5)
        self.conn.close()

    def close(self) -> None:
        """Tell an idle worker to leave; kill it if it does not."""
        try:
            self.conn.send(None)
        except OSError:
            pass
        self.process.join(2)
        self.kill()


def run_local(specs: Sequence[RunSpec], options: RunOptions, jobs: int,
              on_done: OnDone) -> list[dict[str, Any]]:
    """Run over ``jobs`` local worker processes.

    Workers are spawned, not forked: a fork of a process that has loaded
    numba's threading layer is not safe.  A worker that dies (killed, out of
    memory, a crash in compiled code) costs its run only: the run is an
    error and a new worker takes the next one.  With ``options.timeout`` a
    run past its limit is stopped (see the module's description).
    """
    if options.timeout is None and (jobs <= 1 or len(specs) <= 1):
        return run_serial(specs, options, on_done)
    context = get_context("spawn")
    stop = context.Event()
    interruptible = signal.getsignal(signal.SIGINT) is not signal.SIG_IGN
    records: list[dict[str, Any] | None] = [None] * len(specs)
    queue = deque(range(len(specs)))
    limit = options.timeout

    def finish(k: int, record: dict[str, Any]) -> None:
        records[k] = record
        on_done(record)

    def spawn() -> _Worker:
        return _Worker(context, stop, interruptible)

    workers = [spawn() for _ in range(min(jobs, len(specs)))]
    failed_starts = 0
    stopping = False

    def retire(i: int) -> None:
        """Worker ``i`` is gone: record its run as an error, start another."""
        nonlocal failed_starts
        w = workers[i]
        code = w.process.exitcode
        w.kill()
        if w.job is not None:
            finish(w.job, new_record(specs[w.job], "error", "the worker process of this "
                                     f"run ended (exit code {code})", exit_code=1))
        elif not w.ready:
            failed_starts += 1
        workers[i] = spawn() if not stopping and failed_starts < 3 else None

    try:
        while True:
            workers[:] = [w for w in workers if w is not None]
            if not stopping:
                for i, w in enumerate(workers):
                    if w.ready and w.job is None and queue:
                        k = queue.popleft()
                        try:
                            w.send(k, specs[k], options)
                        except OSError:  # it has just died: the run goes to another
                            queue.appendleft(k)
                            retire(i)
                workers[:] = [w for w in workers if w is not None]
            busy = [w for w in workers if w.job is not None]
            starting = [w for w in workers if not w.ready]
            if not busy and (stopping or not queue or not starting):
                break
            wait_s = None
            if limit is not None and busy:
                wait_s = max(0.0, min(w.deadline(limit) for w in busy) - time.monotonic())
            try:
                wait_for([w.conn for w in busy + starting]
                         + [w.process.sentinel for w in busy + starting], timeout=wait_s)
            except KeyboardInterrupt:
                if stopping:  # a second Ctrl-C: do not wait for the runs any longer
                    for w in busy:
                        w.kill()
                        finish(w.job, new_record(specs[w.job], "interrupted", "interrupted",
                                                 exit_code=EXIT_INTERRUPTED))
                        w.job = None
                    break
                stopping = True  # the running solves got Ctrl-C too: they end soon
                stop.set()
                continue
            for i, w in enumerate(workers):
                if w.conn.poll():
                    try:
                        message = w.conn.recv()
                    except (EOFError, OSError):
                        retire(i)
                        continue
                    if message == "ready":
                        w.ready = True
                    else:
                        k, record = message
                        if w.signalled and record["status"] == "interrupted" and not stopping:
                            record = timed_out(specs[k], limit, record, how=(
                                "stopped; best iterate written"
                                if record.get("cost") is not None else "stopped"))
                        w.job = None
                        finish(k, record)
                elif not w.process.is_alive():
                    retire(i)
                elif w.job is not None and limit is not None \
                        and time.monotonic() >= w.deadline(limit):
                    if not w.signalled and _TIMEOUT_SIGNAL is not None:
                        w.ask_to_stop()
                    else:  # it did not stop in time, or cannot be asked to
                        w.kill()
                        finish(w.job, timed_out(specs[w.job], limit, how="killed"))
                        w.job = None
                        workers[i] = spawn() if not stopping else None
            if failed_starts >= 3 and all(w is None for w in workers):
                while queue:
                    k = queue.popleft()
                    finish(k, new_record(specs[k], "error", "no worker process could "
                                         "start", exit_code=1))
    finally:
        stop.set()
        for w in workers:
            if w is None:
                continue
            if w.job is not None or not w.ready:
                w.kill()
            else:
                w.close()
    return [r if r is not None else _not_started(specs[k]) for k, r in enumerate(records)]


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
    limit = options.timeout
    deadlines: dict[int, float] = {}

    def timed_run(spec: RunSpec) -> dict[str, Any]:
        me = threading.get_ident()
        if limit is not None:
            deadlines[me] = time.monotonic() + limit
        try:
            record = run_one(spec, options, batch=session)
        finally:
            deadline = deadlines.pop(me, math.inf)
        if record["status"] == "interrupted" and time.monotonic() >= deadline \
                and not session.stopped:
            record = timed_out(spec, limit, record, how=(
                "stopped at its next sweep; best iterate written"
                if record.get("cost") is not None else "stopped at its next sweep"))
        return record

    with lockstep.session() as session, \
            ThreadPoolExecutor(max_workers=max(1, min(width, len(specs)))) as pool:
        if limit is not None:
            # The session stops a member at its next sweep when its stop flag
            # is true; this flag is true for each run past its own deadline
            # (and for all once session.stop() replaces it with True).
            session.stopped = _PastDeadline(deadlines)
        futures = {pool.submit(timed_run, spec): k for k, spec in enumerate(specs)}

        def cancel() -> None:
            session.stop()  # the running solves end at their next sweep
            for future in futures:
                future.cancel()

        return _collect(specs, futures, as_completed, on_done, cancel=cancel)


class _PastDeadline:
    """A lock-step session's stop flag that is true in a run's thread once that
    run is past its deadline (the session reads the flag in the thread of the
    solve that asks for a sweep)."""

    def __init__(self, deadlines: dict[int, float]) -> None:
        self._deadlines = deadlines

    def __bool__(self) -> bool:
        return time.monotonic() >= self._deadlines.get(threading.get_ident(), math.inf)


def run_dask(specs: Sequence[RunSpec], options: RunOptions, address: str,
             on_done: OnDone) -> list[dict[str, Any]]:
    """Run on an existing Dask cluster (the scheduler at ``address``).

    Every worker must see the problem files and ``DIR`` at the same absolute
    paths (a shared file system) and have mpdopt installed.
    """
    dask, client = connect(address)
    try:
        futures = client.map(run_one, list(specs), options=options, pure=False)
        index = {f: k for k, f in enumerate(futures)}
        return _collect(specs, index, dask.as_completed, on_done,
                        cancel=lambda: client.cancel(futures))
    finally:
        client.close()


def connect(address: str):
    """``(dask.distributed, client)`` of the scheduler at ``address`` (``--dask``).

    The one place both ``mpdopt batch --dask`` and ``mpdopt mpc --runs N
    --dask`` reach a cluster; the caller closes the client.

    Raises
    ------
    ProblemError
        Dask is not installed, or no scheduler answers at ``address`` within 20 s.
    """
    dask = import_dask()
    try:
        return dask, dask.Client(address, timeout="20s")
    except (OSError, ValueError) as exc:
        raise ProblemError(f"cannot reach the Dask scheduler at '{address}': {exc}",
                           path="--dask") from exc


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
