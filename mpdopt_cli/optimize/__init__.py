"""Minimisers with box bounds: ddp, lbfgs, cg, sd and newton-cg, run by one loop.

``minimize(fun, x0, ...)`` is the one entry point; methods are chosen by
name from the one registry :data:`METHODS` (each a
:class:`~mpdopt_cli.optimize.base.Method`, run by
:func:`~mpdopt_cli.optimize.base.run`), the line searches of the
line-search methods from :data:`LINE_SEARCHES`.
"""

from __future__ import annotations

import numpy as np

from ..errors import ProblemError
from .base import OPTIONS, OUTCOMES, STOPS, Method, OptimizeResult, StopRule, check_number, run
from .bounds import Box
from .cg import ConjugateGradient
from ..ddp.method import StagewiseNewton
from .descent import LINE_SEARCHES, LineSearchMethod
from .lbfgs import LBFGS
from .newton_cg import NewtonCG
from .steepest import SteepestDescent

#: The methods by name, in the order the spec lists them
#: (:data:`mpdopt_cli.choices.METHOD_NAMES` after "auto"; "newton-cg" needs ``hessp``).
METHODS: dict[str, type[Method]] = {
    "ddp": StagewiseNewton,
    **{cls.name: LineSearchMethod.over(cls)
       for cls in (LBFGS, ConjugateGradient, SteepestDescent, NewtonCG)},
}

__all__ = ["LINE_SEARCHES", "METHODS", "OPTIONS", "OUTCOMES", "STOPS", "Box", "Method",
           "OptimizeResult", "StopRule", "minimize"]


def minimize(fun, x0, *, method: str = "lbfgs", max_iter: int = 1000, tol: float = 1e-10,
             gtol: float = 1e-8, bounds=None, callback=None, options: dict | None = None,
             stop: str = "stationary", **arguments) -> OptimizeResult:
    """Minimise a smooth cost from its value and gradient, within optional bounds.

    Parameters
    ----------
    fun : callable or Layout
        ``fun(x) -> (f, g)``: the cost (float) and its gradient (ndarray of
        ``x``'s shape).  A non-finite ``f`` at a trial point means the step
        was too long; the line search shrinks it.  Or a problem's
        :class:`~mpdopt_cli.backends.layout.Layout` (its ``fun``; "ddp"
        needs it: it works on the problem's stages).
    x0 : array_like
        Initial guess, any shape; projected onto the bounds first.
    method : {"ddp", "lbfgs", "cg", "sd", "newton-cg"}
        A key of :data:`METHODS`: stagewise Newton with feedback rollouts
        (:mod:`.ddp`), L-BFGS, Polak-Ribière+ conjugate gradient, steepest
        descent, or truncated Newton (needs ``hessp``).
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
    callback : callable, optional
        ``callback(intermediate_result)`` after every iteration, with an
        ``OptimizeResult`` holding ``x, fun, jac, nit, step, gradient_norm``.
        Raising ``StopIteration`` stops the run (status 3).
    options : dict, optional
        Tuning, see :data:`mpdopt_cli.optimize.base.OPTIONS`; only the keys
        the method reads (its ``options``).
    stop : {"stationary", "decrease"}
        The stop tests (:class:`~mpdopt_cli.optimize.base.StopRule`):
        first-order stationarity at the scale of the start (also where the
        decrease left is below the round-off of J), or the decrease test
        ``tol`` of the MPDopt paper beside ``gtol``.
    **arguments
        The method's own (its ``arguments``).  The line-search methods:
        ``line_search`` ({"wolfe", "armijo", "brent"}: strong Wolfe,
        Armijo backtracking, or an exact search by bracketing and Brent's
        method, values only; default "wolfe"), ``memory`` (correction
        pairs kept by L-BFGS; default 30), ``fun_only`` (``fun_only(x) ->
        f``, the cost without its gradient, used where a line search needs
        values only; default ``fun(x)[0]``) and ``hessp`` (``hessp(x, p) ->
        H p``, Hessian times a vector, for "newton-cg").

    Returns
    -------
    OptimizeResult
        ``x, fun, jac, nit, nfev`` (calls to ``fun`` and ``fun_only``),
        ``njev, nhev, status`` (0 converged, 1 iteration limit, 2 failure,
        3 stopped by the callback or interrupted), ``success, message,
        cause, cost_history`` (the cost at ``x0`` and after every iteration,
        length ``nit + 1``), ``step_history, gradient_norm``
        (projected-gradient inf-norm), ``method, line_search`` and the
        method's own fields.  A ``KeyboardInterrupt`` returns the last
        accepted iterate with status 3.

    Raises
    ------
    ProblemError
        An unknown method, line search or option, a method that does not
        apply to the layout, or a bad ``max_iter``, ``tol``, ``gtol`` or
        ``memory`` (a ``ValueError``).
    ValueError
        An argument or option the method does not take, "newton-cg" without
        ``hessp``, or bounds of the wrong shape.
    """
    cls = _lookup(METHODS, method, "method")
    _lookup(dict.fromkeys(STOPS), stop, "stop")
    opts = _options(options, cls)
    check_number(max_iter, "max_iter", integer=True)
    check_number(tol, "tol")
    check_number(gtol, "gtol")
    unknown = sorted(set(arguments) - cls.arguments)
    if unknown:
        takes = ", ".join(sorted(cls.arguments)) or "none"
        raise ValueError(f"method {cls.name!r} takes no argument {unknown[0]!r} "
                         f"(its own arguments: {takes})")
    x0 = np.asarray(x0, dtype=float)
    box = Box(x0.size, None if bounds is None else tuple(
        np.broadcast_to(np.asarray(b, dtype=float), x0.shape).reshape(-1) for b in bounds))
    m = cls(fun, x0.shape, box, opts, **arguments)
    return run(m, x0, box=box, max_iter=int(max_iter), tol=float(tol), gtol=float(gtol),
               callback=callback, stop=stop)


def _lookup(table: dict, name, what: str):
    if name not in table:
        valid = ", ".join(f'"{k}"' for k in table)
        raise ProblemError(f"unknown {what.replace('_', ' ')} {name!r}; valid: {valid}",
                           path=f"solver.{what}")
    return table[name]


def _options(options: dict | None, cls: type[Method]) -> dict:
    """The options, defaults filled in; a key unknown, or one ``cls`` does not read, is an error."""
    opts = dict(OPTIONS)
    for key, value in (options or {}).items():
        if key not in OPTIONS:
            valid = ", ".join(sorted(OPTIONS))
            raise ProblemError(f"unknown optimiser option {key!r}; valid: {valid}",
                               path="solver.options")
        if key not in cls.options:
            reads = ", ".join(sorted(cls.options)) or "none"
            raise ValueError(f"option {key!r} does not apply to method {cls.name!r} "
                             f"(it reads: {reads})")
        opts[key] = value
    return opts
