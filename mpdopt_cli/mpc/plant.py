"""The simulated plant of a closed loop: the problem's own model, changed by ``[mpc.plant]``.

The plant integrates the model's right-hand side f_i (for a descriptor phase
the compiled E⁻¹N, so the plant is solved for dx/dt exactly as the model is)
with the plant's parameter values, plus the disturbance added to dx/dt, over
one held control at a time: the controls are piecewise constant, so each
interval between control updates is one smooth initial-value problem.

* ``integrator = "dop853"``: scipy's ``solve_ivp`` (DOP853, rtol 1e-9,
  atol 1e-12) on each interval.
* ``integrator = "rk4"``: one classical RK4 step per step of the model's
  grid, the map of section 2 of the contract; with no mismatch the plant
  then is the model, step for step.

The running cost of the problem (with the MODEL's parameters: the J the
controller minimises) is integrated alongside, as q in z = [x; q], so the
closed loop's J is measured on the plant's own trajectory.
"""

from __future__ import annotations

import numpy as np
import sympy as sp

from ..backends.base import RK4_C, RK4_W
from ..errors import SolverError
from ..spec.mpc import plant_values

#: solve_ivp's tolerances for the plant (section 8 of the contract).
RTOL, ATOL = 1e-9, 1e-12
_A = (0.0, 0.5, 0.5, 1.0)


class PlantBlowup(SolverError):
    """The plant's state stopped being finite (or the integrator gave up)."""


class Plant:
    """The true system a closed loop runs against.

    Parameters
    ----------
    prep : Prepared
        The compiled problem (its numeric model is the plant's too).
    problem : Problem
        The validated problem with its ``[mpc]`` table.

    Attributes
    ----------
    x0 : ndarray, shape (n,)
        The plant's true initial state (the MODEL's state: with smoothing the
        control states follow the user's states, starting at the model's u(0)).
    p : ndarray
        The plant's parameter vector; ``p_model`` the model's.
    n_user : int
        The user's states (the measured ones).
    """

    def __init__(self, prep, problem) -> None:
        compiled = prep.compiled
        sym = compiled.symbolic
        spec = problem.mpc.plant
        values = plant_values(problem)
        self.phases = compiled.phases
        self.names = list(problem.phase_names)
        self.n, self.m = sym.n, sym.m
        self.n_user = len(sym.state_names)
        self.time_weight = float(sym.time_weight)
        self.p_model = np.array(compiled.p, float)
        self.p = self.p_model.copy()
        for j, s in enumerate(sym.p[:-1]):  # the last entry is the penalty scale
            self.p[j] = values["parameters"][s.name]
        self.same_p = bool(np.array_equal(self.p, self.p_model))
        self.parameters = dict(values["parameters"])
        self.x0 = np.array(compiled.x0, float)
        for name, value in values["initial"].items():
            self.x0[sym.state_names.index(name)] = value
        self.integrator = spec.integrator
        self._disturbance = self._lower(sym, values["disturbance"])

    @staticmethod
    def _lower(sym, exprs: dict) -> list[tuple[int, object]]:
        """Each disturbance as (state index, f(*x, *u, t) -> float)."""
        if not exprs:
            return []
        x = [sp.Symbol(s.name, real=True) for s in sym.x]
        u = [sp.Symbol(s.name, real=True) for s in sym.u]
        out = []
        for name, expr in exprs.items():
            # A parsed, whitelisted sympy tree (never the file's text) printed as numpy.
            fn = sp.lambdify(x + u + [sp.Symbol("t", real=True)], expr, modules="numpy")
            out.append((sym.state_names.index(name), fn))
        return out

    def rhs(self, x: np.ndarray, u: np.ndarray, t: float, phase: int) -> tuple[np.ndarray, float]:
        """(dx/dt of the plant, the model's running cost L) at one point."""
        ph = self.phases[phase]
        tt = np.array([t], float)
        f, L = ph.rhs(x[None], u[None], self.p, tt)
        f = np.array(f[0], float)
        if not self.same_p:
            L = ph.rhs(x[None], u[None], self.p_model, tt)[1]
        for k, fn in self._disturbance:
            f[k] += float(fn(*x, *u, t))
        return f, float(np.asarray(L).reshape(-1)[0])

    def advance(self, x: np.ndarray, u: np.ndarray, t: float, h: float,
                phase: int) -> tuple[np.ndarray, float]:
        """The state after ``h`` seconds under the held input ``u``, and the running cost.

        Raises
        ------
        PlantBlowup
            The state is not finite at the end (or the integrator failed).
        """
        with np.errstate(all="ignore"):
            if self.integrator == "rk4":
                x_new, dq = self._rk4(x, u, t, h, phase)
            else:
                x_new, dq = self._dop853(x, u, t, h, phase)
        if not (np.isfinite(x_new).all() and np.isfinite(dq)):
            raise PlantBlowup(f"the plant's state is not finite from t = {t:.6g} s in phase "
                              f"'{self.names[phase]}'", phase=self.names[phase], time=t)
        return x_new, dq

    def _rk4(self, x, u, t, h, phase):
        # The classical step of the joined system z = [x; q] (section 2).
        acc = np.zeros_like(x)
        lacc = 0.0
        k_prev = None
        for s in range(4):
            xs = x if s == 0 else x + _A[s] * h * k_prev
            k_prev, L = self.rhs(xs, u, t + RK4_C[s] * h, phase)
            acc = acc + RK4_W[s] * k_prev
            lacc += RK4_W[s] * L
        return x + h / 6.0 * acc, h / 6.0 * lacc

    def _dop853(self, x, u, t, h, phase):
        from scipy.integrate import solve_ivp

        def fun(tau, z):
            f, L = self.rhs(z[:-1], u, tau, phase)
            return np.append(f, L)

        sol = solve_ivp(fun, (t, t + h), np.append(x, 0.0), method="DOP853",
                        rtol=RTOL, atol=ATOL)
        if sol.status != 0:
            bad = np.full_like(x, np.nan)
            return bad, np.nan
        z = sol.y[:, -1]
        return np.array(z[:-1]), float(z[-1])

    def point(self, x: np.ndarray, u: np.ndarray, t: float, phase: int) -> tuple[float, np.ndarray]:
        """(Φ_i, the point constraint's f) at the end of a phase (model parameters)."""
        Phi, res = self.phases[phase].point(x[None], u[None], self.p_model, np.array([t], float))
        return float(np.asarray(Phi).reshape(-1)[0]), np.asarray(res, float).reshape(-1)
