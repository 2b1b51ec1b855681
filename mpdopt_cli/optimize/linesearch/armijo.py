"""Backtracking line search with the Armijo condition (Nocedal & Wright, Alg. 3.1).

The step shrinks until ``phi(a) <= phi(0) + c1 a phi'(0)``.  Each new trial
is the minimiser of the parabola through ``phi(0)``, ``phi'(0)`` and
``phi(a)`` (N&W 3.57), kept within ``[0.1 a, 0.5 a]``; a non-finite value
halves the step.  Only cost values are needed.
"""

from __future__ import annotations

from .base import LineSearch, LineSearchResult, Ray, finite


class Armijo(LineSearch):
    """Backtracking: factor 0.5, quadratic interpolation when it helps."""

    name = "armijo"

    def search(self, ray: Ray, alpha0: float, c2: float) -> LineSearchResult:
        f0, s0, c1 = ray.f0, ray.slope0, self.c1
        a = min(alpha0, ray.max_step)
        for _ in range(self.max_iter):
            f = ray.value(a)
            # ``f < f0`` too: a predicted decrease lost to round-off is none.
            if finite(f) and f <= f0 + c1 * a * s0 and f < f0:
                return LineSearchResult(True, a, f)
            a_new = 0.5 * a
            if finite(f):
                den = 2.0 * (f - f0 - s0 * a)
                if den > 0:
                    # The parabola's minimiser; clamp so that one bad model
                    # neither stalls (> 0.5 a) nor collapses (< 0.1 a) the step.
                    a_new = min(max(-s0 * a * a / den, 0.1 * a), 0.5 * a)
            a = a_new
            if ray.stalled(a):
                break
        return LineSearchResult(False, 0.0, f0, "no step with sufficient decrease "
                                "before the step vanished")
