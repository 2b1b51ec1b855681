"""The optimisation loop shared by every method: stop tests, history, result.

A method (:class:`Method` subclass) supplies only a search direction and
what it learns from an accepted step; this module runs the iteration

    d_k = method.direction(...)        on the free variables (see bounds.py)
    a_k = line_search(P(x_k + a d_k))  retried once along steepest descent
    x_{k+1} = P(x_k + a_k d_k)

and stops when the point is first-order stationary (:class:`StopRule`),
on ``max_iter``, a failed line search, a callback raising ``StopIteration``
or a ``KeyboardInterrupt``.  Every outcome's status and message come from
the one table :data:`OUTCOMES`.
"""

from __future__ import annotations

from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass

import numpy as np

from ..status import OUTCOMES, Status, outcome  # noqa: F401  (re-exported)
from .bounds import Box
from .linesearch.base import LineSearch, Ray


class OptimizeResult(dict):
    """The outcome of a minimisation: a dict whose keys are also attributes.

    The same container as scipy's ``OptimizeResult`` (same keys, same
    printed form), defined here because importing ``scipy.optimize`` alone
    costs more start-up time than a cached solve spends optimising.
    """

    #: Keys printed first, in this order (scipy's order); the others follow.
    _ORDER = ("message", "success", "status", "fun", "funl", "x", "xl", "col_ind", "nit",
              "lower", "upper", "eqlin", "ineqlin", "converged", "flag", "function_calls",
              "iterations", "root")
    #: Keys never printed (redundant with others, as in scipy).
    _OMIT = frozenset({"slack", "con", "crossover_nit", "_order_keys"})

    def __getattr__(self, name):
        try:
            return self[name]
        except KeyError as e:
            raise AttributeError(name) from e

    __setattr__ = dict.__setitem__
    __delattr__ = dict.__delitem__

    def __dir__(self):
        return list(self.keys())

    def __repr__(self):
        if not self.keys():
            return type(self).__name__ + "()"
        return _format(self, 0, 1)


def _rank(item) -> int:
    name = item[0].lower()
    order = OptimizeResult._ORDER
    return order.index(name) if name in order else len(order)


def _format(value, indent: int, pad: int) -> str:
    """scipy's layout of a result: right-aligned keys, values indented under them."""
    if isinstance(value, dict):
        width = max(map(len, value.keys())) + pad
        items = sorted((kv for kv in value.items() if kv[0] not in OptimizeResult._OMIT),
                       key=_rank)
        return "\n".join(k.rjust(width) + ": "
                         + _format(v, width + indent + 2, 0).replace("\n", "\n" + " " * (width + 2))
                         for k, v in items)
    with np.printoptions(linewidth=76 - indent, edgeitems=2, threshold=12,
                         formatter={"float_kind": _float10}):
        return str(value)


def _float10(x) -> str:
    """A float in exactly ten characters (scipy's result format)."""
    if np.isposinf(x):
        return "       inf"
    if np.isneginf(x):
        return "      -inf"
    if np.isnan(x):
        return "       nan"
    return np.format_float_scientific(x, precision=3, pad_left=2, unique=False)

#: Options accepted through ``minimize(..., options=...)`` and their defaults.
OPTIONS = {
    "initial_step": None,     # first trial step; None: min(1, 1/|g|_inf)
    "c1": 1e-4,               # sufficient-decrease constant (wolfe, armijo)
    "c2": None,               # curvature constant; None: the method's own
    "step_growth": 10.0,      # cap of the N&W 3.60 ratio for sd and cg
    "ls_max_iter": 50,        # most cost evaluations per line search
    "brent_rtol": 1e-4,       # relative tolerance on the step of "brent"
    "restart_every": None,    # cg restart period; None: the number of variables
    "eta_max": None,          # newton-cg forcing-term cap (None: 0.5)
    "max_cg_iter": None,      # newton-cg inner iterations; None: the number of variables
    "roundoff": 1e-14,        # relative size of a decrease lost to round-off
}


#: Stop tests of :class:`StopRule` (``solver.stop``).
STOPS = ("stationary", "decrease")


class StopRule:
    """When a run has converged: one place for every method.

    ``stop = "stationary"`` (the default): success means first-order
    stationary at a stated scale, the projected gradient's inf-norm below
    ``gtol x max(1, |pg(x0)|_inf)`` -- absolute while the start's gradient
    is at most 1, relative to it above (so scaling J or the variables does
    not change when the run stops) -- or, where round-off hides the rest,
    the decrease still possible below the round-off of J (see
    :func:`_at_roundoff`).  A small decrease, or a step that raised J, says
    nothing about stationarity and never stops the run.

    ``stop = "decrease"``: the source paper's test, J_k - J_{k+1} < ``tol``
    (absolute) after a step that lowered J, beside the absolute gradient
    test ``gtol``.

    Within :func:`one_scale` the runs are the stages of one solve and
    share a scale: each run's start lowers it, none raises it, so a stage
    that starts at a large gradient (a raised penalty's) stops where an
    earlier stage would, not at its own, looser, scale.

    Parameters
    ----------
    stop : {"stationary", "decrease"}
    tol, gtol : float
        As :func:`mpdopt_cli.optimize.minimize`.
    f0, gnorm0 : float
        J and the projected gradient's inf-norm at the start of the run.
    """

    def __init__(self, stop: str, tol: float, gtol: float, f0: float, gnorm0: float) -> None:
        if stop not in STOPS:
            raise ValueError(f"unknown stop test {stop!r}; valid: {', '.join(STOPS)}")
        shared = _SCALE.get()
        if shared is not None:
            if shared and shared[1] <= gnorm0:
                f0, gnorm0 = shared
            else:
                shared[:] = [f0, gnorm0]
        self.stop, self.tol, self.gtol, self.f0 = stop, tol, gtol, f0
        self.scale = max(1.0, gnorm0) if stop == "stationary" else 1.0

    def gradient(self, gnorm: float, f: float):
        """(outcome key, values) when the gradient test holds, else None."""
        if gnorm < self.gtol * self.scale:
            if self.scale > 1.0:
                return "gtol_scaled", dict(gnorm=gnorm, gtol=float(self.gtol),
                                           scale=float(self.scale), f=float(f),
                                           f0=float(self.f0))
            return "gtol", dict(gnorm=gnorm, gtol=float(self.gtol))
        if gnorm == 0:  # a gradient of exactly zero stops the run even with gtol = 0
            return "stationary", {}
        return None

    def decrease(self, decrease: float):
        """(outcome key, values) when the paper's decrease test holds, else None."""
        # tol = 0 leaves the decision to gtol; a rise in J is not convergence
        if self.stop == "decrease" and self.tol > 0 and 0 <= decrease < self.tol:
            return "tol", dict(decrease=float(decrease), tol=float(self.tol))
        return None


#: [J, projected-gradient inf-norm] of the start that sets the scale of the
#: runs within :func:`one_scale` (empty until the first run; None outside).
_SCALE: ContextVar[list | None] = ContextVar("stop_scale", default=None)


@contextmanager
def one_scale():
    """The runs made within share one stop scale (see :class:`StopRule`).

    For runs that continue one solve, such as the stages of a penalty
    continuation, each starting where the last ended at other weights: the
    scale is the least start gradient met so far, so that a stage is never
    stopped by a looser test than an earlier one, and the continuation's
    path does not loosen where the solve stops.
    """
    token = _SCALE.set([])
    try:
        yield
    finally:
        _SCALE.reset(token)


#: A number's exponent without its leading zeros (1e-05 -> 1e-5), compiled at import.


class Objective:
    """The user's cost with counted calls, working on flat vectors.

    Non-finite values (and a finite value with a non-finite gradient) come
    back as ``+inf``: the line searches read that as "step too long".

    Parameters
    ----------
    fun : callable
        ``fun(x) -> (f, g)`` with ``x`` and ``g`` of the shape ``shape``.
    fun_only : callable or None
        ``fun_only(x) -> f``, the cost without its gradient.
    shape : tuple of int
        Shape of the user's variable.
    """

    def __init__(self, fun, fun_only, shape) -> None:
        self._fun = fun
        self._fun_only = fun_only
        self.shape = shape
        self.nfev = 0
        self.njev = 0

    @property
    def has_value_only(self) -> bool:
        return self._fun_only is not None

    def full(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """Cost and flat gradient, shape (n,)."""
        self.nfev += 1
        self.njev += 1
        out = self._fun(x.reshape(self.shape))
        try:
            f, g = out
        except (TypeError, ValueError) as e:
            raise TypeError("`fun` must return a pair (cost, gradient)") from e
        g = np.asarray(g, dtype=float)
        if g.size != x.size:
            raise ValueError(f"`fun` returned a gradient of shape {g.shape}, "
                             f"expected {self.shape}")
        g = g.reshape(-1)
        f = _scalar(f)
        if not (np.isfinite(f) and np.isfinite(g).all()):
            return np.inf, g
        return f, g

    def value(self, x: np.ndarray) -> float:
        """Cost only (``fun_only`` when given, else ``fun``'s first output)."""
        if self._fun_only is None:
            return self.full(x)[0]
        self.nfev += 1
        f = _scalar(self._fun_only(x.reshape(self.shape)))
        return f if np.isfinite(f) else np.inf


def _scalar(f) -> float:
    a = np.asarray(f, dtype=float)
    if a.size != 1:
        raise ValueError(f"the cost must be a scalar, got an array of shape {a.shape}")
    return float(a.item())


@dataclass
class Step:
    """An accepted step, as the methods learn from it.

    Attributes
    ----------
    s, y : ndarray, shape (n,)
        ``x_{k+1} - x_k`` and ``g_{k+1} - g_k``.
    d : ndarray, shape (n,)
        The direction searched (after masking).
    alpha : float
        The accepted step along ``d``.
    pg, pg_new : ndarray, shape (n,)
        Projected gradients at ``x_k`` and ``x_{k+1}``.
    free_new : ndarray of bool, shape (n,)
        Free variables at ``x_{k+1}``.
    """

    s: np.ndarray
    y: np.ndarray
    d: np.ndarray
    alpha: float
    pg: np.ndarray
    pg_new: np.ndarray
    free_new: np.ndarray


class Method:
    """Base class of the search-direction methods.

    Subclasses set ``name`` and ``wolfe_c2`` and implement :meth:`direction`;
    those that learn from steps override :meth:`update` and :meth:`restart`.

    Parameters
    ----------
    n : int
        Number of variables.
    options : dict
        The run's options (see :data:`OPTIONS`), defaults filled in.
    memory : int
        Stored correction pairs (L-BFGS).
    hessp : callable or None
        ``hessp(x, p) -> H p`` on flat vectors (newton-cg).
    """

    name = ""
    #: Curvature constant of the strong Wolfe test suited to the method.
    wolfe_c2 = 0.9
    #: True when the direction carries its own scale, so the trial step is 1
    #: (quasi-Newton and Newton); False for sd and cg (N&W 3.60 instead).
    unit_step = False

    def __init__(self, n: int, options: dict, memory: int = 30, hessp=None) -> None:
        self.n = n
        self.options = options
        self.memory = memory
        self.hessp = hessp
        self.fresh = True

    def direction(self, x, g, pg, free) -> np.ndarray:
        """Search direction at ``x``, zero on the fixed variables.

        Parameters
        ----------
        x, g, pg : ndarray, shape (n,)
            Iterate, gradient and projected gradient.
        free : ndarray of bool, shape (n,)
            The variables the direction may move.
        """
        raise NotImplementedError

    def update(self, step: Step) -> None:
        """Learn from an accepted step."""
        self.fresh = False

    def restart(self) -> None:
        """Forget the past: the next direction is steepest descent."""
        self.fresh = True


def run(fun, x0, method: Method, line_search: LineSearch, *, box: Box, max_iter: int,
        tol: float, gtol: float, callback, fun_only, options: dict,
        stop: str = "stationary") -> OptimizeResult:
    """Run the loop; see :func:`mpdopt_cli.optimize.minimize` for the arguments."""
    x0 = np.asarray(x0, dtype=float)
    shape = x0.shape
    obj = Objective(fun, fun_only, shape)
    x = box.project(x0.reshape(-1).copy())
    st = {"x": x, "f": np.nan, "g": None, "pg": None, "nit": 0}
    costs: list[float] = []
    steps: list[float] = []

    def finish(key: str, **values) -> OptimizeResult:
        status, success, message = outcome(key, **values)
        pg = st["pg"]
        gnorm = float(np.max(np.abs(pg))) if pg is not None and pg.size else (
            0.0 if pg is not None else np.nan)
        return OptimizeResult(
            x=st["x"].reshape(shape), fun=float(st["f"]),
            jac=None if st["g"] is None else st["g"].reshape(shape),
            nit=st["nit"], nfev=obj.nfev, njev=obj.njev, nhev=getattr(method, "nhev", 0),
            status=status, success=success, message=message, cause=key, cost_history=costs,
            step_history=steps, gradient_norm=gnorm, method=method.name,
            line_search=line_search.name)

    try:
        f, g = obj.full(x)
        if not np.isfinite(f):
            st.update(f=np.nan if f == np.inf else f, g=g)
            return finish("nonfinite_x0")
        pg = box.projected_gradient(x, g)
        st.update(f=f, g=g, pg=pg)
        costs.append(f)
        gnorm = float(np.max(np.abs(pg))) if pg.size else 0.0
        rule = StopRule(stop, tol, gtol, f, gnorm)
        done = rule.gradient(gnorm, f)
        if done:
            return finish(done[0], **done[1])
        c2 = options["c2"] if options["c2"] is not None else method.wolfe_c2
        prev = None            # (alpha, g.d) of the last accepted step, for N&W 3.60
        curvature = None       # s.y / y.y of the last step: an inverse curvature scale
        stalled = 0            # steps in a row that lowered neither f nor |pg|
        for _ in range(max_iter):
            free = ~box.fixed(x, g)
            d = box.feasible_direction(x, np.where(free, method.direction(x, g, pg, free), 0.0))
            slope = float(g @ d)
            if not (np.isfinite(slope) and slope < 0):
                method.restart()
                d = box.feasible_direction(x, -pg)
            ls, ray = _search(obj, box, x, f, g, d, method, line_search, prev, c2, options)
            if not ls.success and not method.fresh:
                # Retry once along steepest descent, the past forgotten.
                method.restart()
                d = box.feasible_direction(x, -pg)
                ls, ray = _search(obj, box, x, f, g, d, method, line_search, prev, c2, options)
            if not ls.success:
                if _at_roundoff(f, pg, curvature, options["roundoff"]):
                    return _roundoff(finish, f, pg, curvature, options["roundoff"])
                return finish("line_search", nit=st["nit"], reason=ls.message,
                              gnorm=float(np.max(np.abs(pg))))
            alpha, f_new = ls.alpha, ls.f
            x_new = ray.point(alpha)
            g_new = ray.gradient(alpha)
            s, y = x_new - x, g_new - g
            pg_new = box.projected_gradient(x_new, g_new)
            sy, yy = float(s @ y), float(y @ y)
            if sy > 0 and yy > 0:
                curvature = sy / yy
            method.update(Step(s=s, y=y, d=ray.d, alpha=alpha, pg=pg, pg_new=pg_new,
                               free_new=~box.fixed(x_new, g_new)))
            prev = (alpha, float(g @ ray.d))
            decrease = f - f_new
            gnorm_old = float(np.max(np.abs(pg))) if pg.size else 0.0
            x, f, g, pg = x_new, f_new, g_new, pg_new
            st.update(x=x, f=f, g=g, pg=pg, nit=st["nit"] + 1)
            costs.append(f)
            steps.append(alpha)
            gnorm = float(np.max(np.abs(pg))) if pg.size else 0.0
            if callback is not None:
                try:
                    callback(OptimizeResult(x=x.reshape(shape).copy(), fun=f,
                                            jac=g.reshape(shape).copy(), nit=st["nit"],
                                            step=alpha, gradient_norm=gnorm))
                except StopIteration:
                    return finish("callback")
            done = rule.gradient(gnorm, f) or rule.decrease(decrease)
            if done:
                return finish(done[0], **done[1])
            # Approximate Wolfe steps may leave f flat at round-off while |pg|
            # still falls; when neither falls any more, nothing is left to gain
            # -- a success only where round-off hides the decrease left.
            stalled = stalled + 1 if decrease <= 0 and gnorm >= gnorm_old else 0
            if stalled >= 3:
                if _at_roundoff(f, pg, curvature, options["roundoff"]):
                    return _roundoff(finish, f, pg, curvature, options["roundoff"])
                return finish("stalled", count=stalled, nit=st["nit"], gnorm=gnorm)
        return finish("max_iter", max_iter=max_iter)
    except KeyboardInterrupt:
        return finish("interrupted")


def _roundoff(finish, f, pg, curvature, roundoff) -> OptimizeResult:
    """The round-off outcome, with the scale it was decided at."""
    return finish("roundoff_scaled", best=0.5 * curvature * float(pg @ pg),
                  roundoff=float(roundoff), limit=float(roundoff * abs(f)),
                  gnorm=float(np.max(np.abs(pg))) if pg.size else 0.0)


def _search(obj, box, x, f, g, d, method, line_search, prev, c2, options):
    """One line search along ``d`` from the method's trial step."""
    ray = Ray(obj, box, x, f, g, d)
    alpha0 = _initial_step(method, ray, g, prev, options)
    return line_search.search(ray, alpha0, c2), ray


def _initial_step(method: Method, ray: Ray, g, prev, options) -> float:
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
