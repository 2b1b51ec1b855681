"""Weight matrices of a problem file: scalar, diagonal list or full matrix.

A weight is written as a scalar (that number times the identity), a list (the
diagonal) or a list of lists (the full matrix, which must be symmetric).
:func:`as_matrix` turns any of the three into a ``size x size`` array and
checks that it is positive semidefinite, or positive definite on request.
"""

from __future__ import annotations

import math
import numbers
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import ProblemError, join_key_path

if TYPE_CHECKING:
    import numpy as np

# numpy is imported where a matrix is built, not here: reading and checking a
# file's form (``mpdopt schema``, the file's models) needs none.  Until some
# module has imported numpy no value can be a numpy object, so the type tests
# below look numpy up in sys.modules rather than import it.

#: Relative tolerance of the symmetry test of a full matrix.
SYMMETRY_RTOL = 1e-12
#: Eigenvalues down to ``-EIG_RTOL * max|eig|`` count as zero (round-off).
EIG_RTOL = 1e-12

_FORMS = "a number (times the identity), a list (the diagonal) or a list of lists (a full matrix)"


def show_value(value: Any) -> str:
    """Write a value the way a problem file would (``true``, ``"text"``, ``1.5``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"' if len(value) <= 60 else f'"{value[:57]}..."'
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, (list, tuple)):
        return f"a list of {len(value)} entries"
    if value is None:
        return "nothing"
    return repr(value)


def is_number(value: Any) -> bool:
    """True for an int or float (numpy scalars included), False for a bool."""
    if isinstance(value, bool):
        return False
    np = sys.modules.get("numpy")
    if np is not None and isinstance(value, np.bool_):
        return False
    return isinstance(value, numbers.Real)


def normalize_matrix_spec(value: Any) -> float | list[float] | list[list[float]]:
    """Check the form of a weight and return it as plain floats (no shape test).

    Parameters
    ----------
    value : number, list of numbers or list of lists of numbers
        The weight as written in the file.

    Returns
    -------
    float, list of float or list of list of float
        The same weight with every entry a finite float.

    Raises
    ------
    ProblemError
        With a path relative to the weight (``"[1]"`` or ``"[0][2]"``) when an
        entry is not a finite number or the nesting is wrong.
    """
    np = sys.modules.get("numpy")
    if np is not None and isinstance(value, np.ndarray):
        value = value.tolist()
    if is_number(value):
        return _finite(value, "")
    if not isinstance(value, (list, tuple)):
        raise ProblemError(f"expected {_FORMS}, got {show_value(value)}")
    if all(not isinstance(v, (list, tuple)) for v in value):
        return [_finite(v, f"[{i}]") for i, v in enumerate(value)]
    if all(isinstance(v, (list, tuple)) for v in value):
        return [[_finite(v, f"[{i}][{j}]") for j, v in enumerate(row)]
                for i, row in enumerate(value)]
    raise ProblemError(f"expected {_FORMS}; a list may not mix numbers and lists")


def _finite(value: Any, path: str) -> float:
    if not is_number(value):
        raise ProblemError(f"a weight entry must be a number, got {show_value(value)}",
                           path=path or None)
    x = float(value)
    if not math.isfinite(x):
        raise ProblemError(f"a weight entry must be finite, got {x!r}", path=path or None)
    return x


def as_matrix(spec: Any, size: int, *, path: str, file: str | Path | None = None,
              definite: bool = False, what: str | None = None) -> np.ndarray:
    """Expand a weight to a symmetric ``size x size`` matrix and check its sign.

    Parameters
    ----------
    spec : number, sequence of numbers, sequence of sequences, or ndarray
        A scalar ``s`` (gives ``s * I``), a diagonal of ``size`` entries, or a
        full ``size x size`` matrix, symmetric to a relative ``1e-12``.
    size : int
        The dimension of the weighted vector (``n`` for ``Qx``, ``m`` for ``Qu``).
    path : str
        Key path of the weight, e.g. ``"phases[0].cost.Qx"``, used in errors.
    file : str or Path, optional
        The problem file, used in errors.
    definite : bool, default False
        Require positive definite instead of positive semidefinite.
    what : str, optional
        What ``size`` counts, e.g. ``"one per state"``, for the error message.

    Returns
    -------
    ndarray of float, shape (size, size)
        The symmetric weight (a full matrix is symmetrised exactly as
        ``(A + A.T) / 2``).

    Raises
    ------
    ProblemError
        For a wrong form or shape, a non-finite entry, an asymmetric matrix,
        or a matrix that is not positive (semi)definite. Eigenvalues down to
        ``-1e-12 * max|eig|`` count as zero; a definite matrix needs every
        eigenvalue above ``1e-12 * max|eig|``.
    """
    import numpy as np

    try:
        value = normalize_matrix_spec(spec)
    except ProblemError as exc:
        raise ProblemError(exc.message, file=file, path=join_key_path(path, exc.path)) from None
    sign = "positive definite" if definite else "positive semidefinite"
    count = f" ({what})" if what else ""
    if isinstance(value, float):
        if value < 0 or (definite and value == 0 and size > 0):
            raise ProblemError(f"must be {sign}, got the scalar {value!r}", file=file, path=path)
        return value * np.eye(size)
    if value and isinstance(value[0], list):
        rows = len(value)
        bad_row = next((i for i, r in enumerate(value) if len(r) != size), None)
        if rows != size or bad_row is not None:
            got = (f"row {bad_row} has {_entries(len(value[bad_row]))}" if rows == size
                   else f"got {rows} row{'' if rows == 1 else 's'}")
            raise ProblemError(f"a full matrix here must be {size} x {size}{count}; {got}",
                               file=file, path=path)
        return _check_full(np.array(value, dtype=float), sign, definite, path, file)
    if len(value) != size:
        raise ProblemError(
            f"expected {_FORMS} of size {size}{count}; got a list of {_entries(len(value))}",
            file=file, path=path)
    diag = np.array(value, dtype=float)
    for i, d in enumerate(diag.tolist()):
        if d < 0 or (definite and d == 0):
            raise ProblemError(f"must be {sign}; diagonal entry {d!r} is "
                               f"{'negative' if d < 0 else 'zero'}",
                               file=file, path=f"{path}[{i}]")
    return np.diag(diag)


def _check_full(a: np.ndarray, sign: str, definite: bool, path: str,
                file: str | Path | None) -> np.ndarray:
    import numpy as np

    scale = float(np.max(np.abs(a))) if a.size else 0.0
    diff = np.abs(a - a.T)
    if a.size and np.max(diff) > SYMMETRY_RTOL * scale:
        i, j = np.unravel_index(int(np.argmax(diff)), a.shape)
        raise ProblemError(f"a full matrix must be symmetric; entry [{i}][{j}] = "
                           f"{float(a[i, j])!r} but [{j}][{i}] = {float(a[j, i])!r}",
                           file=file, path=path)
    a = 0.5 * (a + a.T)
    if a.size == 0:
        return a
    eig = np.linalg.eigvalsh(a)
    tol = EIG_RTOL * float(np.max(np.abs(eig)))
    low = float(eig[0])
    if low < -tol or (definite and low <= tol):
        raise ProblemError(f"must be {sign}; its smallest eigenvalue is {low:.6g}",
                           file=file, path=path)
    return a


def _entries(k: int) -> str:
    return f"{k} entr{'y' if k == 1 else 'ies'}"



