"""``trajectory.csv``: the optimal trajectory at every node (section 3).

Header ``t,phase,<states...>,<controls...>`` and, with smoothing, one
``<control>_rate`` column per control.  Numbers are written as ``repr`` of a
float (the shortest string that reads back to the same double), so a file
read back reproduces the arrays bit for bit.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mpdopt_cli.result import Result

TRAJECTORY_NAME = "trajectory.csv"
RATE_SUFFIX = "_rate"


@dataclass
class Trajectory:
    """The columns of ``trajectory.csv``.

    Attributes
    ----------
    t : ndarray, shape (K,)
        Node times, seconds.
    phase : list of str, length K
        The phase's name on each row.
    x : ndarray, shape (K, n)
    u : ndarray, shape (K, m)
    v : ndarray, shape (K, m) or None
        Control rates (the ``_rate`` columns), None when absent.
    """

    t: np.ndarray
    phase: list[str]
    x: np.ndarray
    u: np.ndarray
    v: np.ndarray | None


def header(state_names: list[str], control_names: list[str], rates: bool) -> list[str]:
    """Column names of ``trajectory.csv``."""
    cols = ["t", "phase", *state_names, *control_names]
    if rates:
        cols += [f"{c}{RATE_SUFFIX}" for c in control_names]
    return cols


def _matrix(a: np.ndarray | None, rows: int, cols: int, what: str) -> np.ndarray:
    arr = np.zeros((rows, 0)) if a is None else np.asarray(a, dtype=float)
    if arr.size == 0 and rows * cols == 0:
        return np.zeros((rows, cols))
    if arr.ndim == 1 and cols == 1 and arr.size == rows:
        arr = arr.reshape(rows, 1)
    if arr.shape != (rows, cols):
        raise ValueError(f"result.{what} has shape {arr.shape}, expected {(rows, cols)}")
    return arr


def write_trajectory(result: Result, path: Path) -> Path:
    """Write ``result``'s nodes to ``path`` and return it.

    Parameters
    ----------
    result : Result
        Needs ``t`` (K,), ``phase_index`` (K,), ``x`` (K, n), ``u`` (K, m)
        and optionally ``v`` (K, m).
    path : Path
        The file to write.

    Raises
    ------
    ValueError
        The arrays' shapes do not agree with the names (a programming error
        upstream, not a user's).
    """
    t = np.asarray(result.t, dtype=float).reshape(-1)
    k = t.size
    n, m = len(result.state_names), len(result.control_names)
    x = _matrix(result.x, k, n, "x")
    u = _matrix(result.u, k, m, "u")
    v = None if result.v is None else _matrix(result.v, k, m, "v")
    index = np.asarray(result.phase_index, dtype=int).reshape(-1)
    if index.size != k:
        raise ValueError(f"result.phase_index has {index.size} entries, expected {k}")
    names = [p.name for p in result.phases]
    if k and (index.min() < 0 or index.max() >= len(names)):
        raise ValueError("result.phase_index refers to a phase that does not exist")
    blocks = [x, u] if v is None else [x, u, v]
    values = np.hstack([t.reshape(k, 1), *blocks])
    with path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(header(result.state_names, result.control_names, v is not None))
        for row, i in zip(values.tolist(), index.tolist()):
            # repr of a Python float: 17 significant digits at most, round-trips.
            cells = [repr(float(c)) for c in row]
            writer.writerow([cells[0], names[i], *cells[1:]])
    return path


def read_trajectory(path: Path, state_names: list[str],
                    control_names: list[str]) -> Trajectory:
    """Read ``trajectory.csv`` written by :func:`write_trajectory`.

    Parameters
    ----------
    path : Path
        The file.
    state_names, control_names : list of str
        The names ``summary.json`` lists; the header must match them, with or
        without the ``_rate`` columns.

    Raises
    ------
    ValueError
        Wrong header, a row of the wrong length or a cell that is not a
        number; the message names the line.
    OSError
        The file cannot be read.
    """
    with path.open(newline="", encoding="utf-8") as fh:
        try:
            rows = list(csv.reader(fh))
        except csv.Error as err:  # a cell over the csv module's field limit, a NUL byte
            raise ValueError(f"cannot be read as CSV: {err}") from err
    if not rows:
        raise ValueError("is empty (expected a header line)")
    if len(rows) < 2:
        raise ValueError("has a header and no rows")
    head = rows[0]
    plain = header(state_names, control_names, False)
    with_rates = header(state_names, control_names, True)
    if head == plain:
        rates = False
    elif head == with_rates and control_names:
        rates = True
    else:
        raise ValueError(f"header {','.join(head)!r} does not match the summary's "
                         f"states and controls (expected {','.join(plain)!r})")
    width = len(head)
    n, m = len(state_names), len(control_names)
    numbers = np.empty((len(rows) - 1, width - 1))
    phase: list[str] = []
    for line, row in enumerate(rows[1:], start=2):
        if len(row) != width:
            raise ValueError(f"line {line} has {len(row)} cells, expected {width}")
        try:
            numbers[line - 2, 0] = float(row[0])
            numbers[line - 2, 1:] = [float(c) for c in row[2:]]
        except ValueError as err:
            raise ValueError(f"line {line}: {err}") from err
        phase.append(row[1])
    t = numbers[:, 0].copy()
    x = numbers[:, 1:1 + n].copy()
    u = numbers[:, 1 + n:1 + n + m].copy()
    v = numbers[:, 1 + n + m:].copy() if rates else None
    return Trajectory(t=t, phase=phase, x=x, u=u, v=v)


# ---------------------------------------------------------------------------
# constraints.csv: the hard constraints at every node (section 6)

CONSTRAINTS_NAME = "constraints.csv"
#: Columns that follow each constraint's g column, named ``<g column><suffix>``.
CONSTRAINT_SUFFIXES = (".lower", ".upper", ".multiplier")


def has_constraints(result: Result) -> bool:
    """Whether ``result`` comes from a problem with hard constraints to report."""
    return (getattr(result, "constraint_violation", None) is not None
            and bool(getattr(result, "constraints", None)))


def _entry_columns(entry: dict) -> list[str]:
    """The g columns of one constraint: its name, or ``name[j]`` per component
    when g has several components at each node (a vector point constraint)."""
    g = np.asarray(entry["g"], dtype=float)
    if g.ndim <= 1:
        return [str(entry["name"])]
    return [f"{entry['name']}[{j + 1}]" for j in range(g.shape[1])]


def constraint_columns(entries: list[dict]) -> list[str]:
    """The g columns of ``constraints.csv`` in order of first appearance.

    A constraint that applies in several phases under one name (a state
    bound is one entry per state and phase) shares one column: its phases'
    rows are distinct, as in ``trajectory.csv``.
    """
    columns: list[str] = []
    for entry in entries:
        for col in _entry_columns(entry):
            if col not in columns:
                columns.append(col)
    return columns


def _cell(value: float) -> str:
    return repr(float(value))


def write_constraints(result: Result, path: Path) -> Path:
    """Write ``result.constraints``' node values to ``path`` and return it.

    One row per row of ``trajectory.csv`` (the same ``t`` and ``phase``),
    then per constraint its g column and the columns ``.lower``, ``.upper``
    and ``.multiplier`` (``inf`` for a bound that is absent).  A row where a
    constraint does not apply (another phase; every node but the last for a
    point constraint) has those cells empty.

    Parameters
    ----------
    result : Result
        With ``constraints``: dicts holding ``name``, ``phase``, ``t``
        (node times), ``g`` (shape (nodes,) or (nodes, components)),
        ``lower``, ``upper`` and ``multiplier`` (the shape of ``g``).
    path : Path
        The file to write.

    Raises
    ------
    ValueError
        A constraint names a phase the result does not have, or its arrays
        disagree in length (a programming error upstream, not a user's).
    """
    entries = list(result.constraints or [])
    t = np.asarray(result.t, dtype=float).reshape(-1)
    index = np.asarray(result.phase_index, dtype=int).reshape(-1)
    names = [p.name for p in result.phases]
    columns = constraint_columns(entries)
    width = 4 * len(columns)
    cells = [[""] * width for _ in range(t.size)]
    for entry in entries:
        if entry["phase"] not in names:
            raise ValueError(f"constraint {entry['name']!r} names phase {entry['phase']!r}, "
                             "which the result does not have")
        rows = np.flatnonzero(index == names.index(entry["phase"]))
        times = np.asarray(entry["t"], dtype=float).reshape(-1)
        g = np.asarray(entry["g"], dtype=float)
        if times.size == 0 or g.size % times.size or rows.size == 0:
            raise ValueError(f"constraint {entry['name']!r}: {g.size} values for "
                             f"{times.size} node times")
        g = g.reshape(times.size, -1)
        mult = entry.get("multiplier")
        mult = (np.zeros(g.shape) if mult is None
                else np.asarray(mult, dtype=float).reshape(g.shape))
        cols = [columns.index(c) for c in _entry_columns(entry)]
        for k, tk in enumerate(times):
            # The node's row: the phase's row at that time (node times are
            # the trajectory's own, so the nearest is the same number).
            row = rows[int(np.argmin(np.abs(t[rows] - tk)))]
            for j, col in enumerate(cols):
                cells[row][4 * col:4 * col + 4] = [
                    _cell(g[k, j]), _cell(entry["lower"]), _cell(entry["upper"]),
                    _cell(mult[k, j])]
    with path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(["t", "phase", *[c + s for c in columns for s in ("",) +
                                         CONSTRAINT_SUFFIXES]])
        for tk, i, row in zip(t.tolist(), index.tolist(), cells):
            writer.writerow([repr(float(tk)), names[i], *row])
    return path


def read_constraints(path: Path, entries: list[dict]) -> list[dict]:
    """Read ``constraints.csv`` back into the node arrays of ``entries``.

    Parameters
    ----------
    path : Path
        The file written by :func:`write_constraints`.
    entries : list of dict
        ``summary.json``'s ``constraints`` (``name``, ``kind``, ``phase``
        and the numbers), in order.

    Returns
    -------
    list of dict
        Copies of ``entries`` with ``t``, ``g``, ``lower``, ``upper``,
        ``multiplier`` and ``state`` (the state's name for a state bound,
        else None), bit for bit as written.

    Raises
    ------
    ValueError
        A constraint's columns or rows are missing, or a cell is not a
        number; the message names the column or line.
    OSError
        The file cannot be read.
    """
    with path.open(newline="", encoding="utf-8") as fh:
        try:
            rows = list(csv.reader(fh))
        except csv.Error as err:
            raise ValueError(f"cannot be read as CSV: {err}") from err
    if not rows:
        raise ValueError("is empty (expected a header line)")
    head = rows[0]
    if head[:2] != ["t", "phase"]:
        raise ValueError("must start with the columns t,phase")
    # Columns are read by position, in groups of g and its three suffixed
    # columns: a constraint whose own name ends in ".lower" cannot be taken
    # for another one's bound.
    width = 1 + len(CONSTRAINT_SUFFIXES)
    if (len(head) - 2) % width:
        raise ValueError(f"has {len(head)} columns; expected t, phase and groups of {width}")
    where: dict[str, int] = {}
    for j in range(2, len(head), width):
        expected = [head[j] + s for s in CONSTRAINT_SUFFIXES]
        if head[j + 1:j + width] != expected:
            raise ValueError(f"column {j + 2} is {head[j + 1]!r}; expected {expected[0]!r} "
                             f"after {head[j]!r}")
        where[head[j]] = j
    body = rows[1:]
    for line, row in enumerate(body, start=2):
        if len(row) != len(head):
            raise ValueError(f"line {line} has {len(row)} cells, expected {len(head)}")
    out = []
    for entry in entries:
        name = str(entry["name"])
        if name in where:
            cols = [name]
        else:
            cols = []
            while f"{name}[{len(cols) + 1}]" in where:
                cols.append(f"{name}[{len(cols) + 1}]")
        if not cols:
            raise ValueError(f"has no column {name!r} for constraint {name!r}")
        lines = [k for k, row in enumerate(body)
                 if row[1] == entry["phase"] and row[where[cols[0]]] != ""]
        if not lines:
            raise ValueError(f"has no rows for constraint {name!r} in phase "
                             f"{entry['phase']!r}")
        try:
            t = np.array([float(body[k][0]) for k in lines])
            values = {s: np.array([[float(body[k][where[c] + offset]) for c in cols]
                                   for k in lines])
                      for offset, s in enumerate(("",) + CONSTRAINT_SUFFIXES)}
        except ValueError as err:
            raise ValueError(f"constraint {name!r}: {err}") from err
        shape = (len(lines),) if len(cols) == 1 and name in where else (len(lines), len(cols))
        kind = entry.get("kind")
        prefix = "state_bounds."
        out.append({**entry, "t": t, "g": values[""].reshape(shape),
                    "lower": float(values[".lower"][0, 0]),
                    "upper": float(values[".upper"][0, 0]),
                    "multiplier": values[".multiplier"].reshape(shape),
                    "state": (name[len(prefix):] if kind == "state_bound"
                              and name.startswith(prefix) else None)})
    return out
