"""Gradient-based minimisers with box bounds: sd, cg, lbfgs and newton-cg.

``minimize(fun, x0, ...)`` is the one entry point; methods and line
searches are chosen by name from :data:`METHODS` and :data:`LINE_SEARCHES`.
"""

from __future__ import annotations

import numpy as np

from ..errors import ProblemError
from .base import OPTIONS, OUTCOMES, STOPS, Method, OptimizeResult, StopRule, run
from .bounds import Box
from .cg import ConjugateGradient
from .lbfgs import LBFGS
from .linesearch import Armijo, Brent, LineSearch, StrongWolfe
from .newton_cg import NewtonCG
from .steepest import SteepestDescent

#: Search-direction methods by name ("newton-cg" needs ``hessp``).
METHODS: dict[str, type[Method]] = {
    "sd": SteepestDescent,
    "cg": ConjugateGradient,
    "lbfgs": LBFGS,
    "newton-cg": NewtonCG,
}

#: Line searches by name.
LINE_SEARCHES: dict[str, type[LineSearch]] = {
    "wolfe": StrongWolfe,
    "armijo": Armijo,
    "brent": Brent,
}

__all__ = ["LINE_SEARCHES", "METHODS", "OPTIONS", "OUTCOMES", "STOPS", "Box", "StopRule",
           "minimize"]


def minimize(fun, x0, *, method: str = "lbfgs", line_search: str = "wolfe",
             max_iter: int = 1000, tol: float = 1e-10, gtol: float = 1e-8,
             bounds=None, memory: int = 30, callback=None, fun_only=None, hessp=None,
             options: dict | None = None, stop: str = "stationary") -> OptimizeResult:
    """Minimise a smooth cost from its value and gradient, within optional bounds.

    Parameters
    ----------
    fun : callable
        ``fun(x) -> (f, g)``: the cost (float) and its gradient (ndarray of
        ``x``'s shape).  A non-finite ``f`` at a trial point means the step
        was too long; the line search shrinks it.
    x0 : array_like
        Initial guess, any shape; projected onto the bounds first.
    method : {"lbfgs", "cg", "sd", "newton-cg"}
        Search direction: L-BFGS, Polak-Ribière+ conjugate gradient,
        steepest descent, or truncated Newton (needs ``hessp``).
    line_search : {"wolfe", "armijo", "brent"}
        Strong Wolfe (bracketing and zoom), Armijo backtracking, or an exact
        search (bracketing plus Brent's method, values only).
    max_iter : int
        Most iterations (accepted steps).
    tol : float
        With ``stop = "decrease"``: stop with success when a step lowers the
        cost by less than ``tol`` (absolute; ``0 <= J_k - J_{k+1} < tol``).
    gtol : float
        Stop with success when the projected gradient's inf-norm is below
        ``gtol x max(1, its inf-norm at x0)`` (``stop = "stationary"``) or
        below ``gtol`` (``stop = "decrease"``); tested at ``x0`` too.
    bounds : tuple of array_like, optional
        ``(lb, ub)`` shaped like ``x0`` (or scalars); ``±inf`` allowed.  Every
        iterate stays inside the box.
    memory : int
        Correction pairs kept by L-BFGS.
    callback : callable, optional
        ``callback(intermediate_result)`` after every iteration, with an
        ``OptimizeResult`` holding ``x, fun, jac, nit, step, gradient_norm``.
        Raising ``StopIteration`` stops the run (status 3).
    fun_only : callable, optional
        ``fun_only(x) -> f``, the cost without its gradient, used where a line
        search needs values only; default: ``fun(x)[0]``.
    hessp : callable, optional
        ``hessp(x, p) -> H p``, Hessian times a vector (for "newton-cg").
    options : dict, optional
        Tuning, see :data:`mpdopt_cli.optimize.base.OPTIONS`.
    stop : {"stationary", "decrease"}
        The stop tests (:class:`~mpdopt_cli.optimize.base.StopRule`):
        first-order stationarity at the scale of the start (also where the
        decrease left is below the round-off of J), or the source paper's
        decrease test ``tol`` beside ``gtol``.

    Returns
    -------
    OptimizeResult
        ``x, fun, jac, nit, nfev`` (calls to ``fun`` and ``fun_only``),
        ``njev, nhev, status`` (0 converged, 1 iteration limit, 2 failure,
        3 stopped by the callback or interrupted), ``success, message,
        cost_history`` (the cost at ``x0`` and after every iteration, length
        ``nit + 1``), ``step_history, gradient_norm`` (projected-gradient
        inf-norm), ``method, line_search``.  A ``KeyboardInterrupt`` returns
        the last accepted iterate with status 3.

    Raises
    ------
    ProblemError
        An unknown method, line search or option, or a bad ``max_iter``,
        ``tol``, ``gtol`` or ``memory`` (a ``ValueError``).
    ValueError
        "newton-cg" without ``hessp``, or bounds of the wrong shape.
    """
    method_cls = _lookup(METHODS, method, "method")
    search_cls = _lookup(LINE_SEARCHES, line_search, "line_search")
    _lookup(dict.fromkeys(STOPS), stop, "stop")
    opts = _options(options)
    _check_number(max_iter, "max_iter", integer=True)
    _check_number(tol, "tol")
    _check_number(gtol, "gtol")
    _check_number(memory, "memory", integer=True, positive=True)
    x0 = np.asarray(x0, dtype=float)
    n = x0.size
    box = Box(n, None if bounds is None else tuple(
        np.broadcast_to(np.asarray(b, dtype=float), x0.shape).reshape(-1) for b in bounds))
    if hessp is not None:
        shape, user_hessp = x0.shape, hessp

        def hessp(x, p):
            return user_hessp(x.reshape(shape), p.reshape(shape))
    m = method_cls(n, opts, memory=int(memory), hessp=hessp)
    ls = search_cls(c1=float(opts["c1"]), max_iter=int(opts["ls_max_iter"]),
                    rtol=float(opts["brent_rtol"]))
    return run(fun, x0, m, ls, box=box, max_iter=int(max_iter), tol=float(tol),
               gtol=float(gtol), callback=callback, fun_only=fun_only, options=opts,
               stop=stop)


def _lookup(table: dict, name, what: str):
    if name not in table:
        valid = ", ".join(f'"{k}"' for k in table)
        raise ProblemError(f"unknown {what.replace('_', ' ')} {name!r}; valid: {valid}",
                           path=f"solver.{what}")
    return table[name]


def _options(options: dict | None) -> dict:
    opts = dict(OPTIONS)
    for key, value in (options or {}).items():
        if key not in OPTIONS:
            valid = ", ".join(sorted(OPTIONS))
            raise ProblemError(f"unknown optimiser option {key!r}; valid: {valid}",
                               path="solver.options")
        opts[key] = value
    return opts


def _check_number(value, name: str, *, integer: bool = False, positive: bool = False) -> None:
    ok = isinstance(value, (int, np.integer)) if integer else isinstance(
        value, (int, float, np.integer, np.floating))
    if isinstance(value, bool) or not ok or not np.isfinite(value) or value < 0 or (
            positive and value == 0):
        kind = "a positive integer" if positive else (
            "a non-negative integer" if integer else "a non-negative number")
        raise ProblemError(f"`solver.{name}` must be {kind}, got {value!r}",
                           path=f"solver.{name}")
