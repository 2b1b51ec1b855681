"""The results folder as a whole: check where it goes, write it, read it back, redraw it.

A folder is written into a temporary sibling and renamed into place, so a
reader (or a crash half-way) never sees a folder with some files missing,
and an old folder of the same name is replaced only once the new one is
complete.  Only a folder that mpdopt itself wrote is ever replaced: a
target that holds anything else, or that is (or contains) the working
folder or the home folder, is refused before any work (see
:func:`check_results_folder`).

What a solve produced is never lost to the reporters: ``trajectory.csv``
and ``summary.json`` are written first and last; a figure or the animation
that cannot be drawn is reported in ``summary.json`` (``report_errors``)
and does not stop the write.  Ctrl-C and SIGTERM during the write are held
until the folder is in place.

On Linux a forked copy of the process draws about half of the figures
while this one draws the others and the animation (with a second core
free, the drawing takes about half as long); the copy is waited for before
``summary.json`` is written, and what it fails to draw is drawn here.
"""

from __future__ import annotations

import contextlib
import gc
import json
import math
import os
import re
import select
import shutil
import signal
import sys
import threading
import time
import uuid
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from mpdopt_cli.errors import ProblemError
from mpdopt_cli.report.animation import ANIMATION_NAME, render_animation
from mpdopt_cli.report.csv import (CONSTRAINTS_NAME, TRAJECTORY_NAME, has_constraints,
                                   read_constraints, read_trajectory, write_constraints,
                                   write_trajectory)
from mpdopt_cli.report.summary import SUMMARY_NAME, read_summary, write_summary
from mpdopt_cli.result import PhaseResult, Result
from mpdopt_cli.status import Status

COMPARISON_NAME = "comparison"

#: Every name mpdopt writes into a results folder.  A folder holding only
#: these (and ``summary.json`` among them) is mpdopt's own and may be
#: replaced; anything else in it means the folder is the user's.
RESULT_FILES = frozenset({
    SUMMARY_NAME, TRAJECTORY_NAME, ANIMATION_NAME, CONSTRAINTS_NAME, "cost.png",
    "states.png", "controls.png", "constraints.png", "closed_loop.csv", "closed_loop_states.png",
    "closed_loop_controls.png", "solve_times.png", "runs.csv", "runs.png"})

#: Temporary siblings: ``.NAME.tmp-PID-HEX`` (being written) and
#: ``.NAME.old-PID-HEX`` (the folder being replaced).
_SIBLING = re.compile(r"^\.(?P<name>.+)\.(?:tmp|old)-(?:(?P<pid>\d+)-)?[0-9a-f]{8}$")
#: A sibling without a process id (older versions) is stale after this long.
_STALE_S = 600.0

ReportWarning = Callable[[str], None]


def draw_figures(pairs: Sequence[Any], folder: Path,
                 names: Sequence[str] | None = None) -> list[Path]:
    """:func:`mpdopt_cli.report.figures.draw_figures`, imported on first use.

    That module loads matplotlib; checking a results folder
    (:func:`check_results_folder`, run by ``mpdopt check``) needs none of it.
    """
    from mpdopt_cli.report.figures import draw_figures as draw

    return draw(pairs, folder, names)


#: Figures drawn by a second process while this one draws ``cost.png`` and
#: the animation (:func:`_draw_beside`), about half of the drawing; without
#: an animation ``controls.png`` stays here too.
BESIDE = ("states.png", "controls.png", "constraints.png")
#: Longest wait for the second process, seconds; past it the figures are
#: drawn here instead.
BESIDE_TIMEOUT_S = 120.0


def _can_fork() -> bool:
    # Linux only: fork without exec is unsafe on macOS (system frameworks)
    # and absent on Windows.
    return sys.platform.startswith("linux") and hasattr(os, "fork")


def _spare_core() -> bool:
    """Whether a second process would find a core to itself.

    On a machine whose cores are all busy the two processes only take
    turns, and the copy's own start-up makes the write slower (measured:
    +15 % on two busy cores, -25 % on two idle ones).
    """
    try:
        cores = len(os.sched_getaffinity(0))
        load = os.getloadavg()[0]
    except (AttributeError, OSError):
        return False
    # The load counts this process too: one core's worth of it is ours.
    return cores >= 2 and load < cores - 0.5


def _draw_beside(draw: Callable[[], list[str]]) -> Callable[[], list[str] | None] | None:
    """Run ``draw`` in a forked copy of this process, beside the caller.

    The copy has matplotlib loaded already (the fork comes after its
    import), so it starts drawing at once; it only draws into the staged
    folder and leaves with :func:`os._exit` (no handlers, no buffers
    flushed twice).  SIGINT and SIGTERM are held by the caller's handlers
    (:func:`held_signals`), which the copy inherits, so a Ctrl-C does not
    cut it short.

    Parameters
    ----------
    draw : callable
        Draws and returns the messages of what could not be drawn.

    Returns
    -------
    callable or None
        None when no second process could be started (draw here).  Else a
        function that waits for it and returns its messages, or None when
        it failed or took longer than :data:`BESIDE_TIMEOUT_S` (it is then
        killed: draw those figures here); ``wait(stop=True)`` kills it at
        once (the write is abandoned).
    """
    if not (_can_fork() and _spare_core()):
        return None
    if threading.current_thread() is not threading.main_thread():
        # a write from a batch's worker thread (the lock-step batch): other
        # threads are solving, and a lock one of them holds at the fork would
        # stay held in the copy; draw here
        return None
    from matplotlib.backends.backend_agg import RendererAgg
    from matplotlib.figure import Figure

    # matplotlib's lock around drawing a figure (its font and mathtext
    # caches are shared; RendererAgg.lock before 3.11), held across the
    # fork: no other thread is drawing then, so the copy never inherits
    # those caches half-way through a use.
    render_lock = (getattr(Figure, "_render_lock", None) or getattr(RendererAgg, "lock", None)
                   or contextlib.nullcontext())
    read, write = os.pipe()
    try:
        with render_lock, warnings.catch_warnings():
            # Python 3.12 warns of fork in a threaded process; the copy
            # only draws and exits, taking no lock another thread may hold.
            warnings.simplefilter("ignore", DeprecationWarning)
            pid = os.fork()
    except OSError:
        os.close(read)
        os.close(write)
        return None
    if pid == 0:  # pragma: no cover - the copy (coverage is not collected there)
        code = 1
        try:
            # No collection in the copy: a finaliser of something the solver
            # made (compiled code) could wait on a thread the copy lacks.
            gc.disable()
            os.close(read)
            data = json.dumps(draw()).encode("utf-8")
            while data:
                data = data[os.write(write, data):]
            code = 0
        finally:
            os._exit(code)
    os.close(write)

    def wait(stop: bool = False) -> list[str] | None:
        deadline = time.monotonic() + (0.0 if stop else BESIDE_TIMEOUT_S)
        chunks = []
        try:
            while True:
                ready, _, _ = select.select([read], [], [], max(0.0, deadline - time.monotonic()))
                if not ready:  # too long (or not wanted any more): stop it
                    os.kill(pid, signal.SIGKILL)
                    break
                chunk = os.read(read, 65536)
                if not chunk:
                    break
                chunks.append(chunk)
        finally:
            os.close(read)
            try:
                _, status = os.waitpid(pid, 0)
            except ChildProcessError:  # reaped already (SIGCHLD ignored): trust the pipe
                status = None
        if status is not None and not (os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0):
            return None
        try:
            return [str(m) for m in json.loads(b"".join(chunks).decode("utf-8"))]
        except ValueError:
            return None

    return wait


def _draw_all(result: Result, folder: Path, errors: list[str],
              on_warning: ReportWarning | None, table: Any) -> None:
    """The figures and the animation of one result, into the staged ``folder``.

    With a second process (:func:`_draw_beside`) it draws the largest
    figures while this one draws the others and the animation; if it fails,
    they are drawn here, so the folder is complete either way.
    """
    from mpdopt_cli.report.figures import figure_names

    names = figure_names([(None, result)])
    beside = [n for n in names if n in BESIDE
              and (table is not None or n != "controls.png")]
    here = [n for n in names if n not in beside]

    def draw_group(group: list[str], sink: list[str], warn) -> list[str]:
        draw_or_record("the figures", lambda: draw_figures([(None, result)], folder, group),
                       sink, warn)
        return sink

    wait = _draw_beside(lambda: draw_group(beside, [], None)) if beside and here else None
    if wait is None:
        here = names
    try:
        draw_group(here, errors, on_warning)
        if table is not None:
            draw_or_record(ANIMATION_NAME, lambda: render_animation(result, table,
                                                                    folder / ANIMATION_NAME),
                           errors, on_warning)
    except BaseException:
        if wait is not None:
            wait(stop=True)  # a bad animation table, Ctrl-C: nothing is kept
        raise
    if wait is not None:
        theirs = wait()
        if theirs is None:
            # Whatever the copy left half-written goes; then draw it here.
            for stray in folder.glob(".*.tmp"):
                stray.unlink(missing_ok=True)
            draw_group(beside, errors, on_warning)
        else:
            for message in theirs:
                errors.append(message)
                if on_warning is not None:
                    on_warning(message)


def animation_table(result: Result) -> Any:
    """The problem's ``[output.animation]`` table, or None when it has none."""
    spec = result.problem_spec
    if spec is None:
        return None
    output = spec.get("output") if isinstance(spec, Mapping) else getattr(spec, "output", None)
    if output is None:
        return None
    table = (output.get("animation") if isinstance(output, Mapping)
             else getattr(output, "animation", None))
    # `animation = false` (or true with nothing to draw) means no GIF.
    if table is None or isinstance(table, bool):
        return None
    return table


def _is_results_folder(folder: Path) -> tuple[bool, list[str]]:
    """Whether ``folder`` holds only what mpdopt writes; the foreign names."""
    names = [p.name for p in folder.iterdir()]
    foreign = sorted(n for n in names if n not in RESULT_FILES)
    return (SUMMARY_NAME in names and not foreign), foreign


def _protected(folder: Path) -> str | None:
    """Why ``folder`` must never be replaced (None when it may be)."""
    resolved = folder.resolve()
    cwd = Path.cwd().resolve()
    if resolved == cwd or resolved in cwd.parents:
        return "is the working folder or contains it"
    home = Path.home()
    try:
        home = home.resolve()
    except OSError:  # pragma: no cover - an unreadable home
        pass
    if resolved == home or resolved in home.parents:
        return "is the home folder or contains it"
    if resolved.parent == resolved:
        return "is the root of the file system"
    return None


def check_results_folder(folder: str | Path, *, file: str | Path | None = None,
                         key: str = "--out") -> Path:
    """Check, before any work, that a results folder may be written at ``folder``.

    Allowed: a new folder whose nearest existing ancestor is a writable
    folder, an empty folder, or a folder that mpdopt wrote (only the names of
    :data:`RESULT_FILES`, ``summary.json`` among them), which is replaced.

    Parameters
    ----------
    folder : str or Path
        The results folder asked for.
    file : str or Path, optional
        The problem file that named it (for the message), when it came from
        ``[output] dir``.
    key : str
        The option or key path that named it, e.g. ``"--out"`` or
        ``"output.dir"``.

    Returns
    -------
    Path
        ``folder`` as a Path.

    Raises
    ------
    ProblemError
        The folder is the working or home folder or one of their ancestors,
        the file system's root, a file, a symbolic link, a folder holding
        files mpdopt did not write, or cannot be created.
    """
    folder = Path(folder)
    where = dict(file=file, path=key) if file is not None else dict(path=key)
    if str(folder).strip() == "":
        raise ProblemError("is empty; name a results folder", **where)
    why = _protected(folder)
    if why:
        raise ProblemError(f"'{folder}' {why}; a results folder replaces what is there, "
                           "so name a folder of its own (e.g. results/<name>)", **where)
    if folder.is_symlink():
        raise ProblemError(f"'{folder}' is a symbolic link; name the folder itself", **where)
    if folder.exists():
        if not folder.is_dir():
            raise ProblemError(f"'{folder}' exists and is not a folder; choose another "
                               "results folder", **where)
        try:
            ours, foreign = _is_results_folder(folder)
        except OSError as err:
            raise ProblemError(f"'{folder}' cannot be read: {err.strerror}", **where) from err
        if foreign or (not ours and any(folder.iterdir())):
            shown = ", ".join(repr(n) for n in foreign[:3]) + (" ..." if len(foreign) > 3 else "")
            raise ProblemError(
                f"'{folder}' is not an mpdopt results folder (it holds {shown}); only a "
                "folder that mpdopt wrote is replaced", hint="choose another results "
                "folder, or empty this one yourself", **where)
    parent = folder.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ProblemError(f"'{folder}' cannot be created: '{parent}' is a file", **where)
    if not os.access(parent, os.W_OK | os.X_OK) or (
            folder.exists() and not os.access(folder.absolute().parent, os.W_OK | os.X_OK)):
        raise ProblemError(f"'{folder}' cannot be written: no permission to write in "
                           f"'{parent if not folder.exists() else folder.absolute().parent}'",
                           **where)
    return folder


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, owned by someone else
        return True
    return True


def _clean_stale_siblings(folder: Path) -> None:
    """Remove temporary siblings of ``folder`` that a killed write left behind."""
    parent = folder.parent
    try:
        entries = list(parent.iterdir())
    except OSError:
        return
    now = time.time()
    for entry in entries:
        match = _SIBLING.match(entry.name)
        if not match or match["name"] != folder.name:
            continue
        pid = match["pid"]
        try:
            stale = (not _alive(int(pid))) if pid else now - entry.stat().st_mtime > _STALE_S
        except OSError:
            continue
        if stale:
            shutil.rmtree(entry, ignore_errors=True)


def _swap_into_place(tmp: Path, folder: Path) -> None:
    """Rename ``tmp`` to ``folder``, replacing an existing folder of that name."""
    if not folder.exists():
        os.replace(tmp, folder)
        return
    old = folder.with_name(f".{folder.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    os.replace(folder, old)
    try:
        os.replace(tmp, folder)
    except OSError:
        os.replace(old, folder)
        raise
    shutil.rmtree(old, ignore_errors=True)


@contextmanager
def held_signals() -> Iterator[None]:
    """Hold SIGINT and SIGTERM until the block ends, then act on them.

    A Ctrl-C during the block raises :class:`KeyboardInterrupt` once the
    block is done; a SIGTERM is delivered again with its earlier handler.
    Outside the main thread (signals cannot be handled there) the block runs
    as it is.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []

    def hold(signum, frame) -> None:  # noqa: ARG001 - signal handler signature
        caught.append(signum)

    wanted = [s for s in (signal.SIGINT, getattr(signal, "SIGTERM", None)) if s is not None]
    before = {}
    try:
        for s in wanted:
            before[s] = signal.signal(s, hold)
    except (ValueError, OSError):  # pragma: no cover - no signal support here
        pass
    try:
        yield
    finally:
        for s, handler in before.items():
            signal.signal(s, handler)
    if signal.SIGINT in caught:
        raise KeyboardInterrupt
    if caught:
        os.kill(os.getpid(), caught[0])


@contextmanager
def staged_folder(folder: Path) -> Iterator[Path]:
    """Write a results folder out of sight, then put it in place in one rename.

    Yields a new temporary sibling of ``folder`` to write into; when the
    block ends normally the sibling replaces ``folder`` (an existing folder
    is moved aside and removed only after the rename); when it raises, the
    sibling is removed and ``folder`` is left as it was.  SIGINT and SIGTERM
    are held meanwhile (:func:`held_signals`), and siblings that a killed
    write left behind are removed first.

    Parameters
    ----------
    folder : Path
        The checked destination (:func:`check_results_folder`).
    """
    with held_signals():
        folder.parent.mkdir(parents=True, exist_ok=True)
        _clean_stale_siblings(folder)
        tmp = folder.with_name(f".{folder.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
        tmp.mkdir()
        try:
            yield tmp
            _swap_into_place(tmp, folder)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)


def draw_or_record(what: str, draw: Callable[[], Any], errors: list[str],
                   on_warning: ReportWarning | None) -> None:
    """Draw one figure; a failure is recorded, not raised (the data matter more)."""
    try:
        draw()
    except (KeyboardInterrupt, SystemExit, MemoryError, ProblemError):
        raise  # a wrong animation table is bad input: nothing is written
    except Exception as exc:  # noqa: BLE001 - any failure of a figure is reported
        text = f"{what} could not be drawn: {type(exc).__name__}: {exc}"
        errors.append(text[:500])
        if on_warning is not None:
            on_warning(errors[-1])


def write_results(result: Result, folder: str | Path, *, figures: bool = True,
                  animation: bool = True, started: float | None = None,
                  on_warning: ReportWarning | None = None) -> Path:
    """Write the results folder of section 3 of the contract.

    Writes ``trajectory.csv``, ``constraints.csv`` and ``constraints.png``
    when the problem has hard constraints, ``cost.png``, ``states.png``,
    ``controls.png``, ``animation.gif`` when the problem has an
    ``[output.animation]`` table, and last ``summary.json``, with its
    timings final.

    Parameters
    ----------
    result : Result
        The solve's outcome.  Its ``timings["write_s"]`` (and, with
        ``started``, ``wall_time_s``) are set here.
    folder : str or Path
        The folder to write.  An existing folder is replaced only when mpdopt
        wrote it (:func:`check_results_folder`).
    figures : bool
        Draw the three PNG figures.
    animation : bool
        Draw ``animation.gif`` when the problem asks for it.
    started : float, optional
        ``time.perf_counter()`` when the whole command started: sets
        ``result.wall_time_s`` just before ``summary.json`` is written.
    on_warning : callable, optional
        Called with a message for each figure that could not be drawn.

    Returns
    -------
    Path
        The folder written.

    Raises
    ------
    ProblemError
        ``folder`` may not be written (:func:`check_results_folder`), or the
        animation table is wrong (nothing is written then).
    OSError
        Writing failed (a full disk, say); the old folder, if any, is kept.
    """
    start = time.perf_counter()
    folder = check_results_folder(folder)
    with staged_folder(folder) as tmp:
        write_trajectory(result, tmp / TRAJECTORY_NAME)
        if has_constraints(result):
            write_constraints(result, tmp / CONSTRAINTS_NAME)
        errors: list[str] = []
        table = animation_table(result) if animation else None
        if figures:
            _draw_all(result, tmp, errors, on_warning, table)
        elif table is not None:
            draw_or_record(ANIMATION_NAME, lambda: render_animation(result, table,
                                                                    tmp / ANIMATION_NAME),
                           errors, on_warning)
        result.report_errors = errors
        result.timings["write_s"] = time.perf_counter() - start
        if started is not None:
            result.wall_time_s = time.perf_counter() - started
        write_summary(result, tmp / SUMMARY_NAME)
    return folder


def show_json(value: Any, limit: int = 60) -> str:
    """A short, printable rendering of a JSON value for a message."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _number(value: Any) -> float:
    # summary.json writes a non-finite number as null.
    return math.nan if value is None else float(value)


def _phases(data: dict[str, Any], folder: Path) -> list[PhaseResult]:
    phases = []
    listed = data.get("phases") or []
    if not isinstance(listed, list):
        raise ProblemError(f"{SUMMARY_NAME}: `phases` must be a list, not {show_json(listed)}",
                           file=folder, path="phases")
    for i, p in enumerate(listed):
        try:
            phases.append(PhaseResult(
                name=str(p["name"]), t_start=_number(p["t_start"]),
                t_end=_number(p["t_end"]), steps=int(p["steps"]),
                running_cost=_number(p.get("running_cost", 0.0)),
                point_cost=_number(p.get("point_cost", 0.0)),
                residual=None if p.get("residual") is None else float(p["residual"])))
        except (KeyError, TypeError, ValueError) as err:
            raise ProblemError(f"{SUMMARY_NAME}: phase {i} is incomplete ({err})",
                               file=folder, path=f"phases[{i}]") from err
    if not phases:
        raise ProblemError(f"{SUMMARY_NAME} lists no phases", file=folder, path="phases")
    return phases


def _phase_index(names: list[str], phases: list[PhaseResult], folder: Path) -> np.ndarray:
    """The phase of each row: rows come phase by phase, steps + 1 each."""
    counts = [p.steps + 1 for p in phases]
    if sum(counts) == len(names):
        index = np.repeat(np.arange(len(phases)), counts)
        if all(names[k] == phases[i].name for k, i in enumerate(index)):
            return index
    lookup = {p.name: i for i, p in enumerate(phases)}
    if len(lookup) == len(phases) and all(n in lookup for n in names):
        return np.array([lookup[n] for n in names], dtype=int)
    raise ProblemError(f"the phase column of {TRAJECTORY_NAME} does not match the "
                       f"phases of {SUMMARY_NAME}", file=folder)


def read_results(folder: str | Path) -> Result:
    """Rebuild a :class:`Result` from a results folder.

    Parameters
    ----------
    folder : str or Path
        A folder written by :func:`write_results`.

    Returns
    -------
    Result
        The summary's scalars and the trajectory's arrays, bit for bit as
        written; ``w`` and ``problem_spec`` are None (the folder does not
        hold them).

    Raises
    ------
    ProblemError
        The folder, ``summary.json`` or ``trajectory.csv`` is missing or
        malformed.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ProblemError("is not a results folder (it does not exist or is a file)",
                           file=folder)
    for name in (SUMMARY_NAME, TRAJECTORY_NAME):
        path = folder / name
        if path.exists() and not path.is_file():
            raise ProblemError(f"{name} is not a regular file", file=folder)
    try:
        data = read_summary(folder / SUMMARY_NAME)
    except FileNotFoundError as err:
        raise ProblemError(f"has no {SUMMARY_NAME}; is it a results folder?",
                           file=folder) from err
    except (OSError, ValueError) as err:
        raise ProblemError(f"{SUMMARY_NAME} cannot be read: {err}", file=folder) from err
    for key in ("problem", "states", "controls", "phases"):
        if key not in data:
            raise ProblemError(f"{SUMMARY_NAME} has no `{key}`", file=folder, path=key)
    names = {}
    for key in ("states", "controls"):
        value = data[key]
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise ProblemError(f"{SUMMARY_NAME}: `{key}` must be a list of names, not "
                               f"{show_json(value)}", file=folder, path=key)
        names[key] = value
    states, controls = names["states"], names["controls"]
    phases = _phases(data, folder)
    try:
        traj = read_trajectory(folder / TRAJECTORY_NAME, states, controls)
    except FileNotFoundError as err:
        raise ProblemError(f"has no {TRAJECTORY_NAME}", file=folder) from err
    except (OSError, ValueError) as err:
        raise ProblemError(f"{TRAJECTORY_NAME} {err}", file=folder) from err
    converged = bool(data.get("converged", False))
    try:
        result = Result(
            problem=str(data["problem"]), success=converged,
            status=Status(int(data.get("status", 0 if converged else 1))),
            message=str(data.get("message", "")), nit=int(data.get("iterations", 0)),
            nfev=int(data.get("function_evaluations", 0)),
            cost=_number(data.get("cost")),
            cost_history=[_number(c) for c in data.get("cost_history") or []],
            gradient_norm=_number(data.get("gradient_norm")),
            state_names=states, control_names=controls, phases=phases,
            t=traj.t, phase_index=_phase_index(traj.phase, phases, folder),
            x=traj.x, u=traj.u, v=traj.v, w=None,
            smoothing=bool(data.get("smoothing", traj.v is not None)),
            wall_time_s=_number(data.get("wall_time_s", 0.0)),
            timings={k: v for k, v in (data.get("timings") or {}).items() if v is not None},
            method=str(data.get("method", "")), line_search=str(data.get("line_search", "")),
            backend=str(data.get("backend", "")),
            parameters={k: _number(v) for k, v in (data.get("parameters") or {}).items()},
            durations=[_number(d) for d in data.get("durations") or []],
            active_bound_fraction={k: _number(v) for k, v in
                                   (data.get("active_bound_fraction") or {}).items()},
            projected_gradient_norm=(None if data.get("projected_gradient_norm") is None
                                     else float(data["projected_gradient_norm"])),
            failure=data.get("failure"), source=data.get("source"))
    except (TypeError, ValueError, AttributeError) as err:
        raise ProblemError(f"{SUMMARY_NAME} has a value of the wrong type: {err}",
                           file=folder) from err
    _read_constraints(result, data, folder)
    return result


def _read_constraints(result: Result, data: dict[str, Any], folder: Path) -> None:
    """Set the hard-constraint fields of ``result`` from the summary and
    ``constraints.csv`` (nothing when the summary has no ``constraints``)."""
    if data.get("constraint_violation", None) is None and "constraints" not in data:
        return
    listed = data.get("constraints")
    if not isinstance(listed, list) or not all(
            isinstance(e, dict) and isinstance(e.get("name"), str)
            and isinstance(e.get("phase"), str) for e in listed):
        raise ProblemError(f"{SUMMARY_NAME}: `constraints` must be a list of objects with "
                           f"a `name` and a `phase`, not {show_json(listed)}", file=folder,
                           path="constraints")
    entries: list[dict[str, Any]] = []
    if listed:
        try:
            entries = read_constraints(folder / CONSTRAINTS_NAME, listed)
        except FileNotFoundError as err:
            raise ProblemError(f"{SUMMARY_NAME} lists hard constraints but the folder has "
                               f"no {CONSTRAINTS_NAME}", file=folder) from err
        except (OSError, ValueError) as err:
            raise ProblemError(f"{CONSTRAINTS_NAME} {err}", file=folder) from err
    try:
        result.constraint_violation = _number(data.get("constraint_violation"))
        result.outer_iterations = int(data.get("outer_iterations", 0) or 0)
    except (TypeError, ValueError) as err:
        raise ProblemError(f"{SUMMARY_NAME} has a value of the wrong type: {err}",
                           file=folder) from err
    result.constraints = entries
    result.constraint_state_bounds = {
        e["state"]: (e["lower"], e["upper"]) for e in entries if e.get("state")}
    result.penalty_capped = bool(data.get("penalty_capped", False))
    result.constraint_state = _constraint_state(data.get("constraint_state"), entries)


def _constraint_state(saved: Any, entries: list[dict[str, Any]]):
    """The augmented Lagrangian's end state, for a warm start from a folder.

    The multipliers come from ``constraints.csv`` (J per unit of g, per
    node), the scales and penalties from ``summary.json``; None when either
    is missing or does not match (a warm start then starts the multipliers
    from zero, as a cold solve does).
    """
    if not isinstance(saved, dict) or not entries:
        return None
    from ..constraints.nodes import Multipliers
    try:
        names = [str(n) for n in saved["names"]]
        scale, penalty, start = (np.asarray(saved[key], float)
                                 for key in ("scale", "penalty", "start"))
        if not (len(names) == len(entries) == len(scale) == len(penalty) == len(start)):
            return None
        # the outer loop names each constraint "<phase>/<name>" (a state
        # bound has one entry per phase under one name)
        if [f'{e["phase"]}/{e["name"]}' for e in entries] != names:
            return None
        lam = [np.asarray(e["multiplier"], float) * s for e, s in zip(entries, scale)]
    except (KeyError, TypeError, ValueError):
        return None
    if not all(np.isfinite(x).all() for x in [scale, penalty, start, *lam]) \
            or (scale <= 0).any() or (penalty <= 0).any():
        return None
    return Multipliers(scale, penalty, start, lam, names)


def _labels(folders: Sequence[Path], results: Sequence[Result]) -> list[str]:
    names = [f.name for f in folders]
    if len(set(names)) < len(names):
        names = [str(f) for f in folders]
    return [n if r.problem == Path(n).name else f"{n} ({r.problem})"
            for n, r in zip(names, results)]


def plot_folders(folders: Sequence[str | Path], out: str | Path | None = None) -> list[Path]:
    """Redraw one results folder's figures, or overlay several.

    Parameters
    ----------
    folders : sequence of str or Path
        Results folders.  One: its ``cost.png``, ``states.png`` and
        ``controls.png`` are redrawn in place.  Several: one line per folder
        in each figure, written to ``out``.
    out : str or Path, optional
        Where a comparison goes; default ``<first folder's parent>/comparison``.
        Ignored for a single folder.

    Returns
    -------
    list of Path
        The PNG files written.

    Raises
    ------
    ProblemError
        No folder given, or one cannot be read.
    """
    paths = [Path(f) for f in folders]
    if not paths:
        raise ProblemError("no results folder given")
    results = [read_results(p) for p in paths]
    if len(paths) == 1:
        return draw_figures([(None, results[0])], paths[0])
    target = Path(out) if out is not None else paths[0].parent / COMPARISON_NAME
    if target.exists() and not target.is_dir():
        raise ProblemError("exists and is not a folder", file=target)
    target.mkdir(parents=True, exist_ok=True)
    return draw_figures(list(zip(_labels(paths, results), results)), target)
