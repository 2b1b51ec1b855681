"""Exact line search: bracket a minimum, then Brent's method.

This is the line search of the MPDopt paper: the step minimises the
cost along the ray to a relative tolerance on the step.  A minimum is first
bracketed by golden-ratio expansion from the trial step (or golden
contraction when the trial step already goes up or is not finite), then
located by Brent's parabolic/golden-section iteration (Brent 1973, ch. 5;
the form of Numerical Recipes' ``brent``).  Only cost values are needed.
"""

from __future__ import annotations

from .base import LineSearch, LineSearchResult, Ray, finite

_GOLD = 1.618033988749895           # expansion ratio
_CGOLD = 0.3819660112501051         # 2 - golden ratio: the golden-section fraction


class Brent(LineSearch):
    """Golden bracketing plus Brent minimisation, to ``rtol`` on the step."""

    name = "brent"

    def search(self, ray: Ray, alpha0: float, c2: float) -> LineSearchResult:
        f0 = ray.f0
        budget = [self.max_iter]

        def phi(a: float) -> float:
            budget[0] -= 1
            f = ray.value(a)
            return f if finite(f) else float("inf")

        bracket = _bracket(phi, ray, f0, min(alpha0, ray.max_step), ray.max_step, budget)
        if bracket is None:
            return LineSearchResult(False, 0.0, f0, "no step lowers the cost")
        a, b, c, fb = bracket
        if b == c:
            # Still going down at the end of the projected path.
            return LineSearchResult(True, b, fb)
        x, fx = _brent(phi, a, b, c, fb, self.rtol, budget)
        return LineSearchResult(True, x, fx)


def _bracket(phi, ray, f0, alpha0, max_step, budget):
    """Steps ``a < b <= c`` with ``phi(b) < phi(0)``, ``phi(b) <= phi(a), phi(c)``.

    Returns ``(a, b, c, phi(b))``, with ``b == c`` when the minimum is at the
    end of the path, or None when no lower value was found.
    """
    b = alpha0
    fb = phi(b)
    if not fb < f0:
        # Too long (or not finite): contract towards 0 by the golden fraction.
        c = b
        while budget[0] > 0:
            b = _CGOLD * c
            if ray.stalled(b):
                return None
            fb = phi(b)
            if fb < f0:
                return 0.0, b, c, fb
            c = b
        return None
    a = 0.0
    while budget[0] > 0:
        if b >= max_step:
            return a, b, b, fb
        c = min(b + _GOLD * (b - a), max_step)
        fc = phi(c)
        if fc >= fb:
            return a, b, c, fb
        a, b, fb = b, c, fc
    return a, b, b, fb


def _brent(phi, a, b, c, fb, rtol, budget):
    """Minimise ``phi`` on ``[a, c]`` from ``b`` (Brent's method).

    Stops when the bracket around the best step ``x`` is within
    ``2 (rtol |x| + tiny)``, or when the evaluation budget is spent.
    Infinite values are larger than any other, so they only shrink the
    bracket; a parabola through one of them is rejected for a golden step.
    """
    x = w = v = b
    fx = fw = fv = fb
    d = e = 0.0
    tiny = 1e-16 * c
    while budget[0] > 0:
        tol1 = rtol * abs(x) + tiny
        tol2 = 2.0 * tol1
        xm = 0.5 * (a + c)
        if abs(x - xm) <= tol2 - 0.5 * (c - a):
            break
        golden = True
        if abs(e) > tol1 and finite(fw) and finite(fv):
            # Parabola through (x, fx), (w, fw), (v, fv).
            r = (x - w) * (fx - fv)
            q = (x - v) * (fx - fw)
            p = (x - v) * q - (x - w) * r
            q = 2.0 * (q - r)
            if q > 0:
                p = -p
            q = abs(q)
            e_old, e = e, d
            if abs(p) < abs(0.5 * q * e_old) and q * (a - x) < p < q * (c - x):
                d = p / q
                u = x + d
                if u - a < tol2 or c - u < tol2:
                    d = tol1 if xm >= x else -tol1
                golden = False
        if golden:
            e = (a - x) if x >= xm else (c - x)
            d = _CGOLD * e
        u = x + d if abs(d) >= tol1 else x + (tol1 if d >= 0 else -tol1)
        fu = phi(u)
        if fu <= fx:
            if u >= x:
                a = x
            else:
                c = x
            v, fv, w, fw, x, fx = w, fw, x, fx, u, fu
        else:
            if u < x:
                a = u
            else:
                c = u
            if fu <= fw or w == x:
                v, fv, w, fw = w, fw, u, fu
            elif fu <= fv or v == x or v == w:
                v, fv = u, fu
    return x, fx
