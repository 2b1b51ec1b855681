"""Nonlinear conjugate gradient, Polak-Ribière+ (Nocedal & Wright, 5.44-5.45).

    d_k = -g_k + beta_k d_{k-1},   beta_k = max(0, g_k.(g_k - g_{k-1}) / |g_{k-1}|^2)

with a restart to steepest descent (beta = 0) every ``restart_every``
iterations (default: the number of variables), when consecutive gradients
are far from orthogonal (Powell's test |g_k.g_{k-1}| >= 0.2 |g_k|^2, N&W
5.52), when the set of free variables changes, and, from the loop, when the
direction is not a descent direction.  Gradients are the projected ones.
"""

from __future__ import annotations

import numpy as np

from .base import Direction


class ConjugateGradient(Direction):
    """Polak-Ribière+ conjugate gradient with restarts."""

    name = "cg"
    wolfe_c2 = 0.1

    def __init__(self, n, options, memory=30, hessp=None) -> None:
        super().__init__(n, options, memory, hessp)
        every = options.get("restart_every")
        self.restart_every = int(every) if every else max(n, 1)
        self._free = None     # free variables of the previous direction
        self.restart()

    def restart(self) -> None:
        super().restart()
        self._d = None        # previous direction
        self._g = None        # previous projected gradient
        self._since = 0       # iterations since the last restart

    def direction(self, x, g, pg, free) -> np.ndarray:
        d_prev, g_prev = self._d, self._g
        restart = (d_prev is None or self._since >= self.restart_every
                   or not np.array_equal(free, self._free)
                   or abs(float(pg @ g_prev)) >= 0.2 * float(pg @ pg))
        self._free = free
        if restart:
            self.restart()
            return -pg
        self.fresh = False
        beta = max(0.0, float(pg @ (pg - g_prev)) / float(g_prev @ g_prev))
        return -pg + beta * d_prev

    def update(self, step) -> None:
        # Remember the direction actually searched (the loop may have masked
        # it or fallen back to steepest descent) and the gradient it started from.
        self._d, self._g = step.d, step.pg
        self._since += 1
        self.fresh = False
