"""The line-search methods on the loop's contract: a search direction, a line search.

One :class:`LineSearchMethod` step is

    d_k = direction(x_k, g_k)          on the free variables (see bounds.py)
    a_k = line_search(P(x_k + a d_k))  retried once along steepest descent
    x_{k+1} = P(x_k + a_k d_k)

with the direction from a :class:`~mpdopt_cli.optimize.base.Direction`
(sd, cg, lbfgs, newton-cg) and the line search from
:data:`mpdopt_cli.optimize.LINE_SEARCHES`.  A search that fails also along
steepest descent ends the run, as a success only where the decrease left is
below the round-off of J (:func:`_at_roundoff`); so does a stall, three
steps in a row that lower neither J nor the projected gradient.
"""

from __future__ import annotations

import numpy as np

from ..errors import ProblemError
from .base import OPTIONS, Accepted, Box, Direction, Method, Objective, State, Step, check_number
from .linesearch import Armijo, Brent, LineSearch, StrongWolfe
from .linesearch.base import Ray

#: Line searches by name.
LINE_SEARCHES: dict[str, type[LineSearch]] = {
    "wolfe": StrongWolfe,
    "armijo": Armijo,
    "brent": Brent,
}


class LineSearchMethod(Method):
    """A search direction and a line search, as one method of the loop.

    Subclasses set ``direction`` (see :meth:`over`).

    Parameters
    ----------
    fun : callable or Layout
        ``fun(x) -> (f, g)``, ``x`` and ``g`` of the shape ``shape``; of a
        layout, its ``fun``.
    shape : tuple of int
        The variable's shape.
    box : Box
        The bounds of the flat variable.
    options : dict
        :data:`~mpdopt_cli.optimize.base.OPTIONS`, defaults filled in.
    line_search : {"wolfe", "armijo", "brent"}
    memory : int
        Correction pairs kept by L-BFGS.
    fun_only : callable, optional
        ``fun_only(x) -> f``, the cost without its gradient.
    hessp : callable, optional
        ``hessp(x, p) -> H p`` on ``shape``-shaped arrays (newton-cg).
    """

    #: The search direction's class.
    direction: type[Direction] = Direction
    #: Every option of the table is the line-search methods' (each says which
    #: direction or search reads it).
    options = frozenset(OPTIONS)
    arguments = frozenset({"line_search", "memory", "fun_only", "hessp"})

    @classmethod
    def over(cls, direction: type[Direction]) -> type[LineSearchMethod]:
        """The method of ``direction``: a subclass named after it."""
        return type(f"{direction.__name__}Method", (cls,), {
            "name": direction.name, "direction": direction, "__module__": cls.__module__,
            "__doc__": f"{direction.__doc__.splitlines()[0]} with a line search "
                       f"(:class:`LineSearchMethod`)."})

    @classmethod
    def warm(cls, layout) -> None:
        cls.direction.warm(layout)

    def __init__(self, fun, shape, box: Box, options: dict, *, line_search: str = "wolfe",
                 memory: int = 30, fun_only=None, hessp=None) -> None:
        if line_search not in LINE_SEARCHES:
            valid = ", ".join(f'"{k}"' for k in LINE_SEARCHES)
            raise ProblemError(f"unknown line search {line_search!r}; valid: {valid}",
                               path="solver.line_search")
        check_number(memory, "memory", integer=True, positive=True)
        n = int(np.prod(shape, dtype=int))
        from ..backends import Layout

        if isinstance(fun, Layout):
            fun = fun.fun
        if hessp is not None:
            user_hessp = hessp

            def hessp(x, p):
                return user_hessp(x.reshape(shape), p.reshape(shape))
        self.box = box
        self.opts = options
        self.objective = Objective(fun, fun_only, shape)
        self.dir = self.direction(n, options, memory=int(memory), hessp=hessp)
        self.search = LINE_SEARCHES[line_search](
            c1=float(options["c1"]), max_iter=int(options["ls_max_iter"]),
            rtol=float(options["brent_rtol"]))
        self.c2 = options["c2"] if options["c2"] is not None else self.dir.wolfe_c2
        self.prev = None       # (alpha, g.d) of the last accepted step, for N&W 3.60
        self.curvature = None  # s.y / y.y of the last step: an inverse curvature scale
        self.stalled = 0       # steps in a row that lowered neither f nor |pg|
        self._last = (0.0, 0.0)  # (decrease, |pg|_inf before) of the last step

    def start(self, x):
        f, g = self.objective.full(x)
        return x, f, g

    def step(self, state: State):
        box, method, opts = self.box, self.dir, self.opts
        x, f, g, pg = state.x, state.f, state.g, state.pg
        free = ~box.fixed(x, g)
        d = box.feasible_direction(x, np.where(free, method.direction(x, g, pg, free), 0.0))
        slope = float(g @ d)
        if not (np.isfinite(slope) and slope < 0):
            method.restart()
            d = box.feasible_direction(x, -pg)
        ls, ray = self._search(x, f, g, d)
        if not ls.success and not method.fresh:
            # Retry once along steepest descent, the past forgotten.
            method.restart()
            d = box.feasible_direction(x, -pg)
            ls, ray = self._search(x, f, g, d)
        if not ls.success:
            if _at_roundoff(f, pg, self.curvature, opts["roundoff"]):
                return _roundoff(f, pg, self.curvature, opts["roundoff"])
            return "line_search", dict(nit=state.nit, reason=ls.message,
                                       gnorm=float(np.max(np.abs(pg))))
        alpha, f_new = ls.alpha, ls.f
        x_new = ray.point(alpha)
        g_new = ray.gradient(alpha)
        s, y = x_new - x, g_new - g
        pg_new = box.projected_gradient(x_new, g_new)
        sy, yy = float(s @ y), float(y @ y)
        if sy > 0 and yy > 0:
            self.curvature = sy / yy
        method.update(Step(s=s, y=y, d=ray.d, alpha=alpha, pg=pg, pg_new=pg_new,
                           free_new=~box.fixed(x_new, g_new)))
        self.prev = (alpha, float(g @ ray.d))
        self._last = (f - f_new, float(np.max(np.abs(pg))) if pg.size else 0.0)
        return Accepted(x=x_new, f=f_new, g=g_new, alpha=alpha, pg=pg_new)

    def after_step(self, state: State):
        # Approximate Wolfe steps may leave f flat at round-off while |pg|
        # still falls; when neither falls any more, nothing is left to gain
        # -- a success only where round-off hides the decrease left.
        decrease, gnorm_old = self._last
        self.stalled = self.stalled + 1 if decrease <= 0 and state.gnorm >= gnorm_old else 0
        if self.stalled >= 3:
            roundoff = self.opts["roundoff"]
            if _at_roundoff(state.f, state.pg, self.curvature, roundoff):
                return _roundoff(state.f, state.pg, self.curvature, roundoff)
            return "stalled", dict(count=self.stalled, nit=state.nit, gnorm=state.gnorm)
        return None

    def extras(self) -> dict:
        return dict(nfev=self.objective.nfev, njev=self.objective.njev, nhev=self.dir.nhev,
                    line_search=self.search.name)

    def _search(self, x, f, g, d):
        """One line search along ``d`` from the direction's trial step."""
        ray = Ray(self.objective, self.box, x, f, g, d)
        alpha0 = _initial_step(self.dir, ray, self.prev, self.opts)
        return self.search.search(ray, alpha0, self.c2), ray


def _roundoff(f, pg, curvature, roundoff) -> tuple[str, dict]:
    """The round-off outcome, with the scale it was decided at."""
    return "roundoff_scaled", dict(best=0.5 * curvature * float(pg @ pg),
                                   roundoff=float(roundoff), limit=float(roundoff * abs(f)),
                                   gnorm=float(np.max(np.abs(pg))) if pg.size else 0.0)


def _initial_step(method: Direction, ray: Ray, prev, options) -> float:
    """First trial step of a line search.

    After a restart (and at the first iteration) nothing is known about the
    scale: ``min(1, 1/|d|_inf)`` (``options["initial_step"]`` overrides it).
    Quasi-Newton and Newton directions try 1.  Steepest descent and CG
    assume the first-order change is the same as at the last step, N&W
    (3.60): ``a_{k-1} (g_{k-1} . d_{k-1}) / (g_k . d_k)``, the ratio capped.
    """
    if method.unit_step and not method.fresh:
        return 1.0
    if method.fresh or prev is None:
        if options["initial_step"] is not None:
            return float(options["initial_step"])
        dmax = float(np.max(np.abs(ray.d)))
        return min(1.0, 1.0 / dmax) if dmax > 0 else 1.0
    alpha, gd_prev = prev
    return alpha * min(gd_prev / ray.slope0, options["step_growth"])


def _at_roundoff(f, pg, curvature, roundoff) -> bool:
    """True when the best decrease still possible is lost in round-off.

    Along steepest descent a quadratic model with the inverse curvature
    ``s.y / y.y`` of the last step can lower the cost by at most about
    ``0.5 curvature |pg|^2``; when that is below ``roundoff |f|`` no line
    search can resolve it.  Without a step yet there is no scale: not
    round-off.
    """
    if curvature is None:
        return False
    best = 0.5 * curvature * float(pg @ pg)
    return best <= roundoff * max(abs(f), np.finfo(float).tiny)
