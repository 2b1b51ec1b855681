"""The simulated plant of a closed loop: the problem's own model, changed by ``[mpc.plant]``.

The plant integrates the model's right-hand side f_i (for a descriptor phase
the compiled E⁻¹N, so the plant is solved for dx/dt exactly as the model is)
with the plant's parameter values, plus the disturbance added to dx/dt, over
one held control at a time: the controls are piecewise constant, so each
interval between control updates is one smooth initial-value problem.

* ``integrator = "dop853"``: scipy's ``solve_ivp`` (DOP853, rtol 1e-9,
  atol 1e-12) on each interval.
* ``integrator = "rk4"``: one classical RK4 step per step of the model's
  grid, the map of docs/format.md §2; with no mismatch the plant
  then is the model, step for step.

A guarded phase (section 7) ends where its guard g(x, t) falls to zero:
:meth:`Plant.advance_guarded` finds the crossing on the plant's own
trajectory (with DOP853 by ``solve_ivp``'s terminal event of direction -1,
located by its root finder on the dense output; with RK4 by the sign change
of g between a step's ends, the crossing then located by ``brentq`` on a
fresh RK4 sub-step of length s from the step's start, so the state at the
crossing is the RK4 map's own), and :meth:`Plant.reset` applies the next
phase's x+ = R(x-, t) there, both with the plant's parameters.

The running cost of the problem (with the MODEL's parameters: the J the
controller minimises) is integrated alongside, as q in z = [x; q], so the
closed loop's J is measured on the plant's own trajectory.
"""

from __future__ import annotations

import numpy as np
import sympy as sp

from ..backends.tableau import RK4
from ..errors import SolverError
from ..spec.mpc import plant_values

#: solve_ivp's tolerances for the plant (docs/format.md §8).
RTOL, ATOL = 1e-9, 1e-12
#: RK4's nodes, weights, coupling to the previous stage and denominator
#: (:data:`~mpdopt_cli.backends.tableau.RK4`), read once.
_C, _W, _A, _D = RK4.nodes, RK4.weights, RK4.coupling, RK4.denominator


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
        self._guards = [self._lower_guard(sym, ph.guard) for ph in sym.phases]

    @staticmethod
    def _lower_guard(sym, guard):
        """A phase's guard as g(x, p, t) -> float, or None for an unguarded phase."""
        if guard is None:
            return None
        # The parsed, whitelisted sympy tree of the file's guard, printed as numpy.
        return sp.lambdify(list(sym.x) + list(sym.p) + [sym.t], guard, modules="numpy")

    def guarded(self, phase: int) -> bool:
        """Whether the phase ends at its guard's crossing (section 7)."""
        return self._guards[phase] is not None

    def guard(self, x: np.ndarray, t: float, phase: int) -> float:
        """The phase's guard g(x, t) with the plant's parameters."""
        return float(self._guards[phase](*x, *self.p, t))

    def reset(self, x: np.ndarray, t: float, phase: int) -> np.ndarray:
        """The start state of ``phase`` from the previous phase's end state ``x`` at ``t``.

        x+ = R(x-, t) with the plant's parameters where the phase starts
        with a reset, else ``x`` itself (continuity).
        """
        R = self.phases[phase].reset
        if R is None:
            return np.array(x, float)
        out = R(np.asarray(x, float)[None], np.zeros((1, self.m)), self.p,
                np.array([t], float))[0]
        return np.array(out, float).reshape(-1)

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

    def advance_guarded(self, x: np.ndarray, u: np.ndarray, t: float, h: float,
                        phase: int) -> tuple[np.ndarray, float, float | None]:
        """As :meth:`advance`, stopping early where the phase's guard falls to zero.

        Returns
        -------
        x : ndarray
            The state at ``t + h``, or x- at the crossing.
        dq : float
            The running cost up to there.
        t_cross : float or None
            The crossing's time (None: no crossing within the step, or an
            unguarded phase).
        """
        if not self.guarded(phase):
            x_new, dq = self.advance(x, u, t, h, phase)
            return x_new, dq, None
        with np.errstate(all="ignore"):
            if self.integrator == "rk4":
                x_new, dq, hit = self._rk4_guarded(x, u, t, h, phase)
            else:
                x_new, dq, hit = self._dop853(x, u, t, h, phase, guard=True)
        if not (np.isfinite(x_new).all() and np.isfinite(dq)):
            raise PlantBlowup(f"the plant's state is not finite from t = {t:.6g} s in phase "
                              f"'{self.names[phase]}'", phase=self.names[phase], time=t)
        return x_new, dq, hit

    def _rk4_guarded(self, x, u, t, h, phase):
        x_new, dq = self._rk4(x, u, t, h, phase)
        g0, g1 = self.guard(x, t, phase), self.guard(x_new, t + h, phase)
        if not (g0 > 0.0 and g1 <= 0.0):
            return x_new, dq, None
        from scipy.optimize import brentq

        # g along a fresh RK4 step of length s from the step's start: continuous
        # in s, positive at 0 and not positive at h, so brentq brackets it.
        s = brentq(lambda s: self.guard(self._rk4(x, u, t, s, phase)[0], t + s, phase),
                   0.0, h, xtol=1e-14, rtol=1e-12)
        x_hit, dq_hit = self._rk4(x, u, t, s, phase)
        return x_hit, dq_hit, t + s

    def _rk4(self, x, u, t, h, phase):
        # The classical step of the joined system z = [x; q] (section 2).
        # RK4's coefficients from its tableau, the arithmetic of the backends' step
        acc = np.zeros_like(x)
        lacc = 0.0
        k_prev = None
        for s in range(len(_W)):
            xs = x if s == 0 else x + _A[s] * h * k_prev
            k_prev, L = self.rhs(xs, u, t + _C[s] * h, phase)
            acc = acc + _W[s] * k_prev
            lacc += _W[s] * L
        return x + h / _D * acc, h / _D * lacc

    def _dop853(self, x, u, t, h, phase, guard=False):
        from scipy.integrate import solve_ivp

        def fun(tau, z):
            f, L = self.rhs(z[:-1], u, tau, phase)
            return np.append(f, L)

        events = None
        if guard:
            def event(tau, z):
                return self.guard(z[:-1], tau, phase)
            event.terminal, event.direction = True, -1  # g falls through zero: the phase ends
            events = [event]
        sol = solve_ivp(fun, (t, t + h), np.append(x, 0.0), method="DOP853",
                        rtol=RTOL, atol=ATOL, events=events)
        if sol.status not in (0, 1):
            bad = np.full_like(x, np.nan)
            return (bad, np.nan, None) if guard else (bad, np.nan)
        z = sol.y[:, -1]
        if not guard:
            return np.array(z[:-1]), float(z[-1])
        hit = None
        if sol.status == 1 and len(sol.t_events[0]):
            hit = float(sol.t_events[0][0])
            z = sol.y_events[0][0]
        return np.array(z[:-1]), float(z[-1]), hit

    def point(self, x: np.ndarray, u: np.ndarray, t: float, phase: int) -> tuple[float, np.ndarray]:
        """(Φ_i, the point constraint's f) at the end of a phase (model parameters)."""
        Phi, res = self.phases[phase].point(x[None], u[None], self.p_model, np.array([t], float))
        return float(np.asarray(Phi).reshape(-1)[0]), np.asarray(res, float).reshape(-1)
