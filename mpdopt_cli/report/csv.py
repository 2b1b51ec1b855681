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
