"""The terminal edge: the rich console, live progress and the one error boundary.

Exit codes (docs/format.md §3): 0 converged, 1 solver failure or not
converged, 2 bad input, 130 interrupted.
"""

from __future__ import annotations

import json
import re
import sys
import time
from contextlib import contextmanager
from typing import Iterator

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table
from rich.text import Text

from .errors import MpdoptError, ProblemError, SolverError

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130

#: Characters that must never reach a terminal as they are: the C0 and C1
#: control codes (ESC starts the sequences that move the cursor, clear the
#: screen or set the window title; CR and BS overwrite what was printed), DEL,
#: and the invisible format characters that reorder or hide text (bidi
#: overrides and isolates, zero-width characters, the BOM).
_UNSAFE = re.compile("[\x00-\x1f\x7f-\x9f\u200b-\u200f\u2028-\u202e"
                     "\u2060-\u2069\ufeff]")
_UNSAFE_KEEP_NEWLINES = re.compile("[\x00-\x09\x0b-\x1f\x7f-\x9f\u200b-\u200f"
                                   "\u2028-\u202e\u2060-\u2069\ufeff]")


def _visible(match: re.Match) -> str:
    code = ord(match.group())
    return f"\\x{code:02x}" if code < 0x100 else f"\\u{code:04x}"


def printable(text: object, *, newlines: bool = False) -> str:
    """Text from a file (or anything derived from it) made safe for a terminal.

    Every control or invisible format character becomes a visible escape
    (ESC is shown as ``\\x1b``), so what a problem file says can neither
    drive the terminal nor hide part of a line.  The result is plain text:
    rich markup in it is *not* escaped (see :func:`markup_safe`).

    Parameters
    ----------
    text : object
        Converted with ``str`` first.
    newlines : bool
        Keep line breaks (for messages of several lines); else they are
        escaped too, so a name stays on one line.
    """
    pattern = _UNSAFE_KEEP_NEWLINES if newlines else _UNSAFE
    return pattern.sub(_visible, str(text))


def markup_safe(text: object, *, newlines: bool = False) -> str:
    """:func:`printable`, then rich markup escaped: for a string printed with
    ``markup=True`` (a ``[/x]`` in a name is shown, never parsed)."""
    return escape(printable(text, newlines=newlines))


def plain(text: object) -> Text:
    """A rich :class:`~rich.text.Text` of :func:`printable` text: for table
    cells and titles, which rich would otherwise parse as markup."""
    return Text(printable(text))


#: stderr carries progress and messages; stdout stays clean for --json.
err = Console(stderr=True, highlight=False, soft_wrap=True)
out = Console(highlight=False, soft_wrap=True)


@contextmanager
def error_boundary(*, as_json: bool = False) -> Iterator[None]:
    """Turn our errors into one message and an exit code, never a traceback."""
    try:
        yield
    except ProblemError as exc:
        _fail(str(exc), EXIT_BAD_INPUT, as_json, kind="bad input")
    except SolverError as exc:
        _fail(str(exc), EXIT_FAILED, as_json, kind="solver failure")
    except MpdoptError as exc:
        _fail(str(exc), EXIT_FAILED, as_json, kind="error")
    except KeyboardInterrupt:
        _fail("interrupted", EXIT_INTERRUPTED, as_json, kind="interrupted")


def _fail(message: str, code: int, as_json: bool, kind: str) -> None:
    if as_json:
        print(json.dumps({"error": kind, "message": message, "exit_code": code}))
    err.print(f"[bold red]error[/] ({kind}): {markup_safe(message, newlines=True)}",
              markup=True, highlight=False)
    raise typer.Exit(code)


class Progress:
    """Iteration progress: a live line on a terminal, plain lines when piped.

    Parameters
    ----------
    enabled : bool
        False for ``--quiet``.
    every : float
        Seconds between plain lines when output is not a terminal.
    """

    def __init__(self, enabled: bool = True, every: float = 1.0) -> None:
        self.enabled = enabled
        self.live = enabled and err.is_terminal
        self.every = every
        self._last = 0.0
        self._status = None
        self._stage = None
        self.start = time.perf_counter()

    def note(self, text: str) -> None:
        if self.enabled:
            err.print(printable(text, newlines=True), markup=False, highlight=False)

    def __enter__(self) -> "Progress":
        if self.live:
            self._status = err.status("starting", spinner="dots")
            self._status.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self._status is not None:
            self._status.__exit__(*exc)
            self._status = None

    def __call__(self, state) -> None:
        """The optimiser's ``callback(intermediate_result)``."""
        if not self.enabled:
            return
        step = state.get("step", float("nan"))
        stage = state.get("stage")
        violation = state.get("violation")
        line = (f"iter {state.nit:6d}  J = {state.fun:.10e}  |g| = "
                f"{state.gradient_norm:.3e}  step = {step:.3e}"
                + ("" if violation is None else f"  violation = {violation:.2e}")
                + (f"  (stage {stage})" if stage else ""))
        if self.live:
            self._status.update(plain(line))
            return
        now = time.perf_counter()
        if state.nit <= 1 or now - self._last >= self.every or self._stage != stage:
            self._stage = stage
            self._last = now
            print(line, file=sys.stderr, flush=True)


def summary_table(result, folder) -> Table:
    """The short table printed at the end of a solve."""
    table = Table(title=plain(f"mpdopt: {result.problem}"), show_header=False, box=None)
    table.add_column(style="bold")
    table.add_column()
    rows = [("cost J", f"{result.cost:.10e}")]
    for ph in result.phases:
        res = "" if ph.residual is None else f", |f| = {ph.residual:.3e}"
        rows.append((f"  {ph.name}", f"running {ph.running_cost:.6e}, point "
                     f"{ph.point_cost:.6e}{res}"))
    rows += [("iterations", str(result.nit)),
             ("gradient", f"{result.gradient_norm:.3e}"),
             ("wall time", f"{result.wall_time_s:.2f} s "
                           f"(compile {result.timings.get('compile_s', 0):.2f} s)"),
             ("method", f"{result.method} / {result.line_search} ({result.backend})"),
             *constraint_rows(result),
             ("status", ("converged: " if result.success else "NOT converged: ")
              + result.message.removeprefix("converged: ")),
             ("results", str(folder))]
    # Every cell as plain text: phase names, messages and paths come from files.
    for label, value in rows:
        table.add_row(plain(label), plain(value))
    return table


#: Rows of the end table for constraints; the rest are in summary.json.
MAX_CONSTRAINT_ROWS = 20


def constraint_rows(result) -> list[tuple[str, str]]:
    """The end table's rows for hard constraints (none without them).

    One row for them all (the largest violation, the augmented-Lagrangian
    updates, whether a penalty reached its cap), then one per constraint:
    its name, phase, largest violation, where (phase and time), active
    nodes and largest multiplier.
    """
    violation = getattr(result, "constraint_violation", None)
    if violation is None:
        return []
    entries = list(getattr(result, "constraints", None) or [])
    outer = getattr(result, "outer_iterations", None)
    head = f"largest violation {violation:.3e}"
    tol = _constraint_tol(result)
    if tol is not None:
        head += f" (constraint_tol {tol:g})"
    if outer is not None:
        head += f", {outer} multiplier updates"
    if getattr(result, "penalty_capped", False):
        head += ", penalty capped (see docs/constraints.md)"
    rows = [("constraints", head)]
    for entry in entries[:MAX_CONSTRAINT_ROWS]:
        worst = entry.get("max_violation")
        at = entry.get("t_max_violation")
        where = "" if at is None else f" at {entry.get('phase')}, t = {float(at):.4g} s"
        rows.append((f"  {entry.get('name')}",
                     f"violation {_number(worst, '.3e')}{where}; "
                     f"{_count(entry.get('active_nodes'), 'active node')}; "
                     f"|multiplier| <= {_number(entry.get('multiplier_max'), '.3g')}"))
    if len(entries) > MAX_CONSTRAINT_ROWS:
        rows.append(("  ...", f"{len(entries) - MAX_CONSTRAINT_ROWS} more in summary.json"))
    return rows


def _constraint_tol(result) -> float | None:
    """``solver.constraint_tol`` of the problem solved, when the result has it."""
    solver = getattr(getattr(result, "problem_spec", None), "solver", None)
    tol = getattr(solver, "constraint_tol", None)
    return None if tol is None else float(tol)


def _number(value, spec: str) -> str:
    return "n/a" if value is None else format(float(value), spec)


def _count(value, what: str) -> str:
    n = int(value or 0)
    return f"{n} {what}{'' if n == 1 else 's'}"
