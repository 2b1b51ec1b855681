"""The one optimisation loop and the contract of the methods it runs.

:func:`run` owns everything that is the same for every method: the start
(cost, gradient, projected gradient; a start that is not finite), the stop
tests (:class:`StopRule`), the callback after every accepted step, the
iteration limit, an interrupt, and the result (:class:`OptimizeResult`,
its status and message from the one table :data:`OUTCOMES`).  A method
(:class:`Method`) supplies only what differs: its evaluation of the start
and one accepted step at a time,

    x_0, f_0, g_0 = method.start(P(x0))
    x_{k+1}, f_{k+1}, g_{k+1} = method.step(state_k)   (or an outcome that ends the run)

with ``P`` the projection onto the box bounds (bounds.py).  The
line-search methods are one such method (:mod:`.descent`) over a search
direction (:class:`Direction`: sd, cg, lbfgs, newton-cg); the stagewise
Newton method is another (:mod:`.ddp`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ProblemError
from ..status import OUTCOMES, Status, outcome  # noqa: F401  (re-exported)
from .bounds import Box
from .result import OptimizeResult
from .stop import STOPS, StopRule, one_scale  # noqa: F401  (re-exported)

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


def check_number(value, name: str, *, integer: bool = False, positive: bool = False) -> None:
    """Bad input unless ``value`` is a finite number >= 0 (an integer, > 0, where asked).

    Raises
    ------
    ProblemError
        Naming ``solver.<name>``.
    """
    ok = isinstance(value, (int, np.integer)) if integer else isinstance(
        value, (int, float, np.integer, np.floating))
    if isinstance(value, bool) or not ok or not np.isfinite(value) or value < 0 or (
            positive and value == 0):
        kind = "a positive integer" if positive else (
            "a non-negative integer" if integer else "a non-negative number")
        raise ProblemError(f"`solver.{name}` must be {kind}, got {value!r}",
                           path=f"solver.{name}")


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


class Direction:
    """Base class of the search directions of the line-search methods.

    Subclasses set ``name`` and ``wolfe_c2`` and implement :meth:`direction`;
    those that learn from steps override :meth:`update` and :meth:`restart`.
    :class:`~mpdopt_cli.optimize.descent.LineSearchMethod` runs them.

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
    #: Hessian-vector products used so far (newton-cg counts its own).
    nhev = 0

    def __init__(self, n: int, options: dict, memory: int = 30, hessp=None) -> None:
        self.n = n
        self.options = options
        self.memory = memory
        self.hessp = hessp
        self.fresh = True

    @classmethod
    def warm(cls, layout) -> None:
        """Compile (or load) what the direction's first use on ``layout`` would
        (:meth:`Method.warm` of its line-search method); by default nothing."""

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


@dataclass
class State:
    """Where the loop stands: the last accepted iterate, as :meth:`Method.step` sees it.

    Attributes
    ----------
    x : ndarray, shape (n,)
        The iterate (flat, inside the box).
    f : float
        The cost at ``x``.
    g, pg : ndarray, shape (n,)
        The gradient and the projected gradient at ``x``.
    gnorm : float
        The projected gradient's inf-norm.
    nit : int
        Accepted steps so far.
    """

    x: np.ndarray
    f: float
    g: np.ndarray | None = None
    pg: np.ndarray | None = None
    gnorm: float = float("nan")
    nit: int = 0


@dataclass
class Accepted:
    """A step that :meth:`Method.step` took: the new iterate and what it knows there.

    Attributes
    ----------
    x : ndarray, shape (n,)
        The new iterate (inside the box).
    f : float
        The cost at ``x`` (finite).
    g : ndarray, shape (n,)
        The gradient at ``x``.
    alpha : float
        The step length accepted (the result's ``step_history``).
    pg : ndarray, shape (n,), optional
        The projected gradient at ``x`` when the method formed it already;
        else the loop forms it.
    """

    x: np.ndarray
    f: float
    g: np.ndarray
    alpha: float
    pg: np.ndarray | None = None


class Method:
    """The contract between a minimisation method and the loop (:func:`run`).

    A method is built once per run (``__init__``, its ``prepare``), then the
    loop calls :meth:`start` once and :meth:`step` until a stop test holds.

    Rules for implementing a method:

    * Set ``name`` (its key in :data:`mpdopt_cli.optimize.METHODS`),
      ``options`` (the keys of :data:`OPTIONS` it reads: any other is an
      error, never ignored) and ``arguments`` (the keyword arguments of
      :func:`mpdopt_cli.optimize.minimize` beyond the loop's that its
      constructor takes; any other is an error).
    * The constructor takes ``(fun, shape, box, options, **arguments)``:
      the user's cost (a callable ``fun(x) -> (f, g)``, or the problem's
      :class:`~mpdopt_cli.backends.layout.Layout` for a method that works
      on the layout), the shape of the variable, the :class:`Box` of the
      bounds and the options with their defaults filled in.
    * :meth:`applicable` says why the method cannot run on a layout (used
      by ``method = "auto"`` and, through :meth:`require`, by the error for
      a method asked by name); :meth:`warm` builds what the method compiles.
    * :meth:`start` evaluates the start; :meth:`step` takes one accepted
      step from the loop's :class:`State`, or ends the run with an outcome
      key of :data:`OUTCOMES` (a failure, or a success the method alone can
      judge, such as a decrease left below round-off).  It never tests the
      gradient, the iteration limit or the callback: the loop does, the
      same way for every method.  It must leave the state it was given
      unchanged: an interrupt during a step ends the run at that state.
    * :meth:`after_step` may end the run after the loop's stop tests did not
      (a stall); :meth:`extras` gives the result's method-specific fields.
    """

    #: The method's name (its key in the registry).
    name: str = ""
    #: The keys of :data:`OPTIONS` the method reads.
    options: frozenset[str] = frozenset()
    #: The keyword arguments the constructor takes beyond ``fun, shape, box, options``.
    arguments: frozenset[str] = frozenset()

    @classmethod
    def applicable(cls, layout) -> str | None:
        """Why the method cannot run on ``layout``, or None when it can."""
        return None

    @classmethod
    def require(cls, layout) -> None:
        """Bad input unless the method runs on ``layout`` (a method asked for by name).

        Raises
        ------
        ProblemError
            At ``solver.method``, saying why (:meth:`applicable`).
        """
        why = cls.applicable(layout)
        if why is not None:
            raise ProblemError(f'method "{cls.name}" does not apply: {why}; use "lbfgs"',
                               path="solver.method")

    @classmethod
    def warm(cls, layout) -> None:
        """Do once per problem what the first run on ``layout`` would (build, compile
        or load the method's kernels), so that it is counted as compile time."""

    def start(self, x: np.ndarray) -> tuple[np.ndarray, float, np.ndarray | None]:
        """Evaluate the start.

        Parameters
        ----------
        x : ndarray, shape (n,)
            The start, projected onto the box.

        Returns
        -------
        x : ndarray, shape (n,)
            The start as the method holds it (``x`` itself, or what the
            method's own evaluation settled on).
        f : float
            The cost there; a value that is not finite ends the run
            ("nonfinite_x0").
        g : ndarray, shape (n,) or None
            The gradient there (None allowed where ``f`` is not finite).
        """
        raise NotImplementedError

    def step(self, state: State) -> Accepted | tuple[str, dict]:
        """One accepted step from ``state``, or ``(outcome key, its values)`` to end the run."""
        raise NotImplementedError

    def after_step(self, state: State) -> tuple[str, dict] | None:
        """The method's own end after an accepted step the stop tests passed (default: none)."""
        return None

    def extras(self) -> dict:
        """Result fields of the method: ``nfev``, ``njev``, ``nhev``, ``line_search``, ...

        Called once, when the run ends (whatever the outcome).
        """
        return {}


def run(method: Method, x0, *, box: Box, max_iter: int, tol: float, gtol: float,
        callback=None, stop: str = "stationary") -> OptimizeResult:
    """Run ``method`` from ``x0`` until a stop test holds.

    Parameters
    ----------
    method : Method
        Built for this run.
    x0 : array_like
        The start, any shape (the result's ``x`` and ``jac`` have it).
    box : Box
        The bounds of the flat variable; ``x0`` is projected onto it.
    max_iter, tol, gtol, callback, stop
        As :func:`mpdopt_cli.optimize.minimize`.

    Returns
    -------
    OptimizeResult
        As :func:`mpdopt_cli.optimize.minimize`, with :meth:`Method.extras`.
    """
    x0 = np.asarray(x0, dtype=float)
    shape = x0.shape
    state = State(x=box.project(x0.reshape(-1).copy()), f=np.nan)
    costs: list[float] = []
    steps: list[float] = []

    def finish(key: str, **values) -> OptimizeResult:
        status, success, message = outcome(key, **values)
        pg = state.pg
        gnorm = float(np.max(np.abs(pg))) if pg is not None and pg.size else (
            0.0 if pg is not None else np.nan)
        result = OptimizeResult(
            x=state.x.reshape(shape), fun=float(state.f),
            jac=None if state.g is None else state.g.reshape(shape),
            nit=state.nit, nfev=0, njev=0, nhev=0, status=status, success=success,
            message=message, cause=key, cost_history=costs, step_history=steps,
            gradient_norm=gnorm, method=method.name)
        result.update(method.extras())
        return result

    try:
        x, f, g = method.start(state.x)
        state.x = x
        if not np.isfinite(f):
            state.g = g
            return finish("nonfinite_x0")
        pg = box.projected_gradient(x, g)
        state.f, state.g, state.pg = f, g, pg
        state.gnorm = gnorm = float(np.max(np.abs(pg))) if pg.size else 0.0
        costs.append(f)
        if not np.isfinite(gnorm):
            return finish("line_search", nit=0, reason="non-finite derivatives", gnorm=gnorm)
        rule = StopRule(stop, tol, gtol, f, gnorm)
        done = rule.gradient(gnorm, f)
        if done:
            return finish(done[0], **done[1])
        while state.nit < max_iter:
            out = method.step(state)
            if not isinstance(out, Accepted):
                return finish(out[0], **out[1])
            pg = box.projected_gradient(out.x, out.g) if out.pg is None else out.pg
            decrease = state.f - out.f
            state.x, state.f, state.g, state.pg, state.nit = out.x, out.f, out.g, pg, state.nit + 1
            state.gnorm = gnorm = float(np.max(np.abs(pg))) if pg.size else 0.0
            costs.append(out.f)
            steps.append(out.alpha)
            if not np.isfinite(gnorm):
                return finish("line_search", nit=state.nit, reason="non-finite derivatives",
                              gnorm=gnorm)
            if callback is not None:
                try:
                    callback(OptimizeResult(x=state.x.reshape(shape).copy(), fun=state.f,
                                            jac=state.g.reshape(shape).copy(), nit=state.nit,
                                            step=out.alpha, gradient_norm=gnorm))
                except StopIteration:
                    return finish("callback")
            done = rule.gradient(gnorm, state.f) or rule.decrease(decrease) or \
                method.after_step(state)
            if done:
                return finish(done[0], **done[1])
        return finish("max_iter", max_iter=max_iter)
    except KeyboardInterrupt:
        return finish("interrupted")
