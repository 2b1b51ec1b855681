"""Limited-memory BFGS: the two-loop recursion (Nocedal & Wright, Alg. 7.4).

The last ``memory`` pairs ``(s_i, y_i)`` define the inverse-Hessian
approximation; the initial matrix is ``gamma I`` with ``gamma = s.y / y.y``
of the newest pair (N&W 7.20).  A pair with ``s.y <= 1e-10 |s| |y|`` would
break positive definiteness and is skipped.  With bounds the recursion runs
on the free variables only: every inner product is restricted to them, the
reduced form of the L-BFGS-B subspace step.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from .base import Direction

#: A pair is kept only when s.y > _CURV |s| |y| (the curvature condition
#: with a margin against round-off).
_CURV = 1e-10


class LBFGS(Direction):
    """L-BFGS with ``memory`` correction pairs."""

    name = "lbfgs"
    wolfe_c2 = 0.9
    unit_step = True

    def __init__(self, n, options, memory=30, hessp=None) -> None:
        super().__init__(n, options, memory, hessp)
        self._pairs: deque = deque(maxlen=max(int(memory), 1))
        self._S = self._Y = self._rho = None
        self._head = 0

    @classmethod
    def warm(cls, layout) -> None:
        """The compiled two-loop recursion, on tiny inputs of the solve's types."""
        if _two_loop_compiled is not None:
            one, row = np.ones((1, 1)), np.ones(1)
            _two_loop_compiled(one, one, row, row)

    def restart(self) -> None:
        super().restart()
        self._pairs.clear()
        self._head = 0

    def direction(self, x, g, pg, free) -> np.ndarray:
        if free.all():
            q = pg.copy()
            pairs = list(self._pairs)
        else:
            # Restrict each pair to the free variables; keep those that
            # still satisfy the curvature condition there.
            q = np.where(free, pg, 0.0)
            pairs = []
            for s, y, _ in self._pairs:
                s, y = np.where(free, s, 0.0), np.where(free, y, 0.0)
                sy = _curvature(s, y)
                if sy is not None:
                    pairs.append((s, y, 1.0 / sy))
        self.fresh = not pairs
        if not pairs:
            return -q
        if _two_loop_compiled is not None and len(pairs) > 4:
            if free.all():  # the ring buffers hold exactly these pairs
                order = (self._head - len(pairs) + np.arange(len(pairs))) % self._S.shape[0]
                S, Y, rho = self._S[order], self._Y[order], self._rho[order]
            else:
                S = np.array([pr[0] for pr in pairs])
                Y = np.array([pr[1] for pr in pairs])
                rho = np.array([pr[2] for pr in pairs])
            return -_two_loop_compiled(S, Y, rho, q)
        alphas = []
        for s, y, rho in reversed(pairs):
            a = rho * float(s @ q)
            q -= a * y
            alphas.append(a)
        s, y, rho = pairs[-1]
        q *= 1.0 / (rho * float(y @ y))          # gamma = s.y / y.y  (N&W 7.20)
        for (s, y, rho), a in zip(pairs, reversed(alphas)):
            b = rho * float(y @ q)
            q += (a - b) * s
        return -q

    def update(self, step) -> None:
        sy = _curvature(step.s, step.y)
        if sy is not None:
            self._pairs.append((step.s, step.y, 1.0 / sy))
            # The same pairs in preallocated ring buffers, for the compiled loop.
            if self._S is None:
                size = self._pairs.maxlen
                self._S, self._Y = np.empty((size, step.s.size)), np.empty((size, step.s.size))
                self._rho = np.empty(size)
            self._S[self._head], self._Y[self._head] = step.s, step.y
            self._rho[self._head] = 1.0 / sy
            self._head = (self._head + 1) % self._S.shape[0]
        self.fresh = not self._pairs


def _two_loop(S: np.ndarray, Y: np.ndarray, rho: np.ndarray, q: np.ndarray) -> np.ndarray:
    """H q by the two-loop recursion over pairs S, Y (m, n), oldest first.

    The same arithmetic as :meth:`LBFGS.direction`'s loop, as one compiled
    function: with a memory of 100 the Python loop's per-operation overhead
    costs more than a gradient sweep of the examples.
    """
    m = S.shape[0]
    q = q.copy()
    alpha = np.empty(m)
    for i in range(m - 1, -1, -1):
        a = rho[i] * np.dot(S[i], q)
        q -= a * Y[i]
        alpha[i] = a
    q *= 1.0 / (rho[m - 1] * np.dot(Y[m - 1], Y[m - 1]))
    for i in range(m):
        b = rho[i] * np.dot(Y[i], q)
        q += (alpha[i] - b) * S[i]
    return q


try:  # numba is a dependency; without it the Python loop does the same work
    # mpdopt's njit: its cache folder can never stop the import
    from ..backends._numba_env import njit as _njit
except ImportError:  # pragma: no cover
    _two_loop_compiled = None
else:
    _two_loop_compiled = _njit(cache=True, error_model="numpy")(_two_loop)


def _curvature(s: np.ndarray, y: np.ndarray) -> float | None:
    """``s.y`` when the pair passes the curvature test, else None."""
    sy = float(s @ y)
    if sy > _CURV * np.sqrt(float(s @ s) * float(y @ y)):
        return sy
    return None
