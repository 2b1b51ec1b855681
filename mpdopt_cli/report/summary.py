"""``summary.json``: the scalar outcome of a solve (section 3 of the contract).

The file holds :meth:`Result.summary` and nothing that depends on the
trajectory (that lives in ``trajectory.csv``).  JSON has no NaN or infinity,
so a non-finite number is written as ``null`` and the file stays valid JSON
for every reader (``json.loads`` in other languages, ``jq``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from mpdopt_cli.result import Result

SUMMARY_NAME = "summary.json"

#: The timings every summary carries (section 3 of the contract), in seconds.
TIMING_KEYS = ("load_s", "compile_s", "solve_s", "write_s")

#: The keys of each entry of ``constraints`` (section 6 of the contract), in
#: this order; the node arrays a Result carries beside them are not written.
CONSTRAINT_KEYS = ("name", "kind", "phase", "max_violation", "t_max_violation",
                   "active_nodes", "multiplier_max")


def json_safe(value: Any) -> Any:
    """Return ``value`` as plain JSON types, non-finite floats as ``None``.

    Parameters
    ----------
    value : object
        Nested dicts, lists, tuples, numpy scalars and arrays, strings,
        numbers, booleans and None.

    Returns
    -------
    object
        The same structure built from ``dict``, ``list``, ``str``, ``int``,
        ``float``, ``bool`` and ``None`` only.
    """
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return [json_safe(v) for v in value.tolist()]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bool) or value is None or isinstance(value, (str, int)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to {SUMMARY_NAME}")


def summary_dict(result: Result, *, write_s: float | None = None) -> dict[str, Any]:
    """The content of ``summary.json`` for ``result``.

    Parameters
    ----------
    result : Result
        The solve's outcome.
    write_s : float, optional
        Seconds spent writing the folder; fills ``timings.write_s`` when the
        result does not carry it (only the writer can measure it).

    Returns
    -------
    dict
        JSON-safe: every key of :meth:`Result.summary`, with all four
        ``timings`` present (a timing nobody measured is ``null``).
    """
    data = result.summary()
    timings = dict(data.get("timings") or {})
    if write_s is not None and "write_s" not in timings:
        timings["write_s"] = float(write_s)
    for key in TIMING_KEYS:
        timings.setdefault(key, None)
    data["timings"] = timings
    data.update(constraint_summary(result))
    _mark_guards(data, result)
    return json_safe(data)


def _mark_guards(data: dict[str, Any], result: Result) -> None:
    """Each phase ended by a guard gains ``"guard": {"value": g at its end}`` (section 7)."""
    for entry in getattr(result, "constraints", None) or []:
        if entry.get("kind") != "guard" or not len(entry.get("g", ())):
            continue
        for phase in data.get("phases", []):
            if phase.get("name") == entry.get("phase"):
                phase["guard"] = {"value": float(np.real(entry["g"][-1]))}


def constraint_summary(result: Result) -> dict[str, Any]:
    """The hard-constraint keys of ``summary.json`` (section 6 of the contract).

    Parameters
    ----------
    result : Result
        The solve's outcome.  ``constraint_violation`` None (or absent) means
        the problem has no hard constraints.

    Returns
    -------
    dict
        Empty without hard constraints.  Else ``constraint_violation`` (the
        largest violation), ``constraints`` (one dict per constraint with
        exactly :data:`CONSTRAINT_KEYS`), ``penalty_capped`` and
        ``outer_iterations`` (the augmented-Lagrangian updates).  A phase
        whose point constraint is hard contributes only its ``terminal``
        term to ``cost_terms.point``, which is the result's ``point_cost``.
    """
    violation = getattr(result, "constraint_violation", None)
    if violation is None:
        return {}
    entries = getattr(result, "constraints", None) or []
    data: dict[str, Any] = {
        "constraint_violation": float(violation),
        "constraints": [{key: _plain(entry.get(key)) for key in CONSTRAINT_KEYS}
                        for entry in entries]}
    capped = getattr(result, "penalty_capped", None)
    if capped is not None:
        data["penalty_capped"] = bool(capped)
    outer = getattr(result, "outer_iterations", None)
    if outer is not None:
        data["outer_iterations"] = int(outer)
    state = getattr(result, "constraint_state", None)
    if state is not None and len(state.names) == len(entries):
        # What a warm start from this folder (--init) needs besides the
        # multipliers, which constraints.csv holds per node: the scales and
        # penalties the outer loop ended with, constraint by constraint in
        # the order of `constraints`.
        data["constraint_state"] = {
            "names": list(state.names),
            "scale": [float(v) for v in state.scale],
            "penalty": [float(v) for v in state.penalty],
            "start": [float(v) for v in state.start]}
    return data


def _plain(value: Any) -> Any:
    # numpy scalars from the constraint core become Python numbers.
    return value.item() if isinstance(value, np.generic) else value


def write_summary(result: Result, path: Path, *, write_s: float | None = None) -> Path:
    """Write ``summary.json`` to ``path`` (indent 2, valid JSON) and return it."""
    text = json.dumps(summary_dict(result, write_s=write_s), indent=2, allow_nan=False)
    path.write_text(text + "\n", encoding="utf-8")
    return path


def read_summary(path: Path) -> dict[str, Any]:
    """Read ``summary.json``.

    Raises
    ------
    ValueError
        The file is not JSON or not a JSON object (the caller names the file).
    OSError
        The file cannot be read.
    """
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except RecursionError as err:  # a document nested thousands deep
        raise ValueError("is nested too deeply to be a summary") from err
    if not isinstance(data, dict):
        raise ValueError("is not a JSON object")
    return data
