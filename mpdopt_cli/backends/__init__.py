"""Backends: the forward RK4 sweep and its exact discrete adjoint.

``BACKENDS`` maps a name to the class's import path; :func:`make_backend`
picks one (``"auto"``: the fastest available; ``"numpy"`` inside a
:func:`lockstep.session` batches the sweeps of solves that share a model).  The compiled backend is
imported on first use, so commands that never solve (``check`` of a bad
file, ``schema``) start without loading numba.
"""

from __future__ import annotations

import importlib

from ..errors import ProblemError
from .base import Backend, Evaluation
from .layout import Layout
from .numpy_backend import NumpyBackend

BACKENDS: dict[str, str] = {
    "numba": "mpdopt_cli.backends.numba_backend:NumbaBackend",
    "numpy": "mpdopt_cli.backends.numpy_backend:NumpyBackend",
    # interpreted: no compilation per model (backends/tape_backend.py)
    "tape": "mpdopt_cli.backends.tape_backend:TapeBackend",
}


def backend_class(name: str) -> type[Backend]:
    """The class registered as ``name``; ImportError when its library is missing."""
    module, _, attr = BACKENDS[name].partition(":")
    return getattr(importlib.import_module(module), attr)


def make_backend(name: str, model) -> Backend:
    """Build the backend called ``name`` (``"auto"``, ``"numba"``, ``"numpy"``)."""
    if name == "auto":
        try:
            return backend_class("numba")(model)
        except ImportError:  # numba is a dependency; without it, the reference
            return NumpyBackend(model)
    if name not in BACKENDS:
        raise ProblemError(f"unknown backend '{name}'; choose one of: auto, "
                           + ", ".join(sorted(BACKENDS)), path="solver.backend")
    if name == "numpy":
        from . import lockstep
        session = lockstep.current()
        if session is not None:  # solves of one model batch their sweeps
            return session.backend(model)
    return backend_class(name)(model)


__all__ = ["BACKENDS", "Backend", "Evaluation", "Layout", "NumpyBackend", "backend_class",
           "make_backend"]
