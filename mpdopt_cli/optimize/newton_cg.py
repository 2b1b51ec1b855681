"""Truncated Newton: CG on ``H p = -g`` stopped early (Nocedal & Wright, Alg. 7.1).

The inner conjugate-gradient iteration stops when the residual falls below
``min(0.5, sqrt(|g| / |g_0|)) |g|`` (N&W's superlinear forcing sequence 7.3,
made scale-free by the first gradient: our costs start anywhere from 1 to
1e9, and an absolute ``sqrt(|g|)`` would leave the solve loose at the end) or,
Steihaug-style, at the first direction of non-positive curvature: the
iterate so far is returned.  When it happens at once the Hessian is
indefinite along -g; the system is then damped, (H + μI) p = -g with μ
above the curvature found (Levenberg-Marquardt style), and solved again; μ
shrinks by 4 after every iteration that needed it.  The step then goes to the
chosen line search, trying 1 first.  With bounds the system is solved on the
free variables.
"""

from __future__ import annotations

import numpy as np

from .base import Direction


class NewtonCG(Direction):
    """Line-search truncated Newton with Hessian-vector products ``hessp``."""

    name = "newton-cg"
    wolfe_c2 = 0.9
    unit_step = True

    @classmethod
    def warm(cls, layout) -> None:
        """The complex-step Hessian-vector product's sweep (complex kernels), once."""
        w = layout.initial()
        with np.errstate(all="ignore"):
            layout.hessp(w, np.ones_like(w))

    def __init__(self, n, options, memory=30, hessp=None) -> None:
        if hessp is None:
            raise ValueError("method 'newton-cg' needs Hessian-vector products: pass "
                             "`hessp(x, p) -> H p`")
        super().__init__(n, options, memory, hessp)
        cap = options.get("max_cg_iter")
        self.max_cg_iter = int(cap) if cap else max(n, 1)
        self.nhev = 0
        self.fresh = False
        self.g0 = None
        self.mu = 0.0
        self.eta_max = float(options.get("eta_max") or 0.5)

    def direction(self, x, g, pg, free) -> np.ndarray:
        self.fresh = False
        r0 = np.where(free, pg, 0.0)
        gnorm = float(np.linalg.norm(r0))
        if gnorm == 0:
            return -r0
        if self.g0 is None:
            self.g0 = gnorm
        eta = min(self.eta_max, np.sqrt(gnorm / self.g0))
        self.mu *= 0.25
        for _ in range(30):  # damping increases: at most ~30 doublings
            z, curvature = self._solve(x, r0, free, gnorm, eta)
            if z is not None:
                return z
            # p·(H + μI)·p <= 0 along p = -g: lift μ above that curvature.
            self.mu = max(2.0 * self.mu, 2.0 * abs(curvature) + 1e-12)
        return -r0

    def _solve(self, x, r0, free, gnorm, eta):
        """CG on (H + μI) z = -g; (None, curvature) on negative curvature at once."""
        z = np.zeros_like(r0)
        r = r0.copy()
        p = -r
        rr = gnorm * gnorm
        for j in range(self.max_cg_iter):
            hp = np.where(free, self._hessp(x, p), 0.0) + self.mu * p
            php = float(p @ hp)
            if not (np.isfinite(php) and php > 0):
                if j == 0:
                    return None, (php / float(p @ p) if np.isfinite(php) else 1.0)
                return z, 0.0
            a = rr / php
            z += a * p
            r = r + a * hp
            rr_new = float(r @ r)
            if np.sqrt(rr_new) < eta * gnorm:
                break
            p = -r + (rr_new / rr) * p
            rr = rr_new
        return z, 0.0

    def _hessp(self, x, p) -> np.ndarray:
        self.nhev += 1
        return np.asarray(self.hessp(x, p), dtype=float).reshape(-1)

    def update(self, step) -> None:
        self.fresh = False
