"""The one-dimensional problem a line search solves, and its contract.

A line search minimises ``phi(a) = f(P(x + a d))`` over steps ``a > 0``
along a descent direction ``d`` (``P`` is the projection onto the box; the
identity without bounds).  A non-finite value at a trial step means the step
was too long, never an error: every search shrinks the step then.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class LineSearchResult:
    """Outcome of one line search.

    Attributes
    ----------
    success : bool
        True when an acceptable step was found.
    alpha : float
        The accepted step (0.0 on failure).
    f : float
        ``phi(alpha)``, the cost at the accepted point.
    message : str
        Why it failed, empty on success.
    """

    success: bool
    alpha: float
    f: float
    message: str = ""


class Ray:
    """The projected path ``a -> P(x + a d)`` and the cost along it.

    Parameters
    ----------
    objective : Objective
        The counted cost (see :class:`mpdopt_cli.optimize.base.Objective`).
    box : Box
        The bounds; the path is projected onto them.
    x : ndarray, shape (n,)
        The current iterate, inside the box.
    f : float
        Cost at ``x``.
    g : ndarray, shape (n,)
        Gradient at ``x``.
    d : ndarray, shape (n,)
        Search direction, feasible at ``x`` (no component leaves the box at
        once) and a descent direction: ``g . d < 0``.
    """

    def __init__(self, objective, box, x, f, g, d) -> None:
        self.objective = objective
        self.box = box
        self.x = x
        self.d = d
        self.f0 = float(f)
        self.slope0 = float(g @ d)
        # Beyond the last breakpoint the projected path stands still: a
        # search never needs to look further.
        self.max_step = box.last_breakpoint(x, d)
        # Gradients already computed at trial steps: the best one (lowest
        # cost) and the latest one, so that the accepted point rarely costs
        # one more evaluation.
        self._full: dict[float, tuple[float, np.ndarray]] = {}

    def point(self, a: float) -> np.ndarray:
        """The point ``P(x + a d)``, shape (n,)."""
        return self.box.project(self.x + a * self.d)

    def stalled(self, a: float) -> bool:
        """True when the step ``a`` no longer moves the point in floating point."""
        return bool(np.array_equal(self.point(a), self.x))

    def slope(self, a: float, g: np.ndarray) -> float:
        """``phi'(a)`` (from the right) given the gradient ``g`` at ``P(x + a d)``.

        Components clipped at a bound no longer move, so they drop out.
        """
        if not self.box.active:
            return float(g @ self.d)
        return float(g @ np.where(self.box.moving(self.x, self.d, a), self.d, 0.0))

    def value(self, a: float) -> float:
        """``phi(a)``; uses the value-only cost when there is one."""
        if a in self._full:
            return self._full[a][0]
        if self.objective.has_value_only:
            return self.objective.value(self.point(a))
        return self.evaluate(a)[0]

    def evaluate(self, a: float) -> tuple[float, float]:
        """``(phi(a), phi'(a))``; the slope is NaN where the value is not finite."""
        if a in self._full:
            f, g = self._full[a]
        else:
            f, g = self.objective.full(self.point(a))
            if np.isfinite(f):
                self._remember(a, f, g)
        if not np.isfinite(f):
            return np.inf, np.nan
        return f, self.slope(a, g)

    def gradient(self, a: float) -> np.ndarray:
        """Gradient at ``P(x + a d)``, reused when a trial computed it."""
        if a in self._full:
            return self._full[a][1]
        f, g = self.objective.full(self.point(a))
        self._remember(a, f, g)
        return g

    def _remember(self, a: float, f: float, g: np.ndarray) -> None:
        best = min(self._full.items(), key=lambda kv: kv[1][0], default=None)
        self._full = {a: (f, g)}
        if best is not None and best[1][0] < f:
            self._full[best[0]] = best[1]


class LineSearch:
    """Base class of the line searches.

    Subclasses set ``name`` and implement :meth:`search`.

    Parameters
    ----------
    c1 : float
        Sufficient-decrease constant of the Armijo condition.
    max_iter : int
        Most cost evaluations in one search.
    rtol : float
        Relative tolerance on the step, for searches that minimise exactly.
    """

    name = ""

    def __init__(self, *, c1: float = 1e-4, max_iter: int = 50, rtol: float = 1e-4) -> None:
        self.c1 = c1
        self.max_iter = max_iter
        self.rtol = rtol

    def search(self, ray: Ray, alpha0: float, c2: float) -> LineSearchResult:
        """Find a step along ``ray`` starting from the trial step ``alpha0``.

        Parameters
        ----------
        ray : Ray
            The path and the cost along it; ``ray.slope0 < 0``.
        alpha0 : float
            First trial step, > 0.
        c2 : float
            Curvature constant of the strong Wolfe condition (used by the
            searches that test it).

        Returns
        -------
        LineSearchResult
        """
        raise NotImplementedError


def finite(v: float) -> bool:
    """True for a finite float (``math.isfinite`` that accepts numpy scalars)."""
    return bool(np.isfinite(v))
