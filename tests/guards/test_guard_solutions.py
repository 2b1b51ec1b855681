"""Guarded switches against solutions found independently of the solver.

* A ball dropped from rest with no control, guard y, reset vy⁺ = -e vy⁻:
  the impact time and the rebound against the closed form.
* A one-dimensional guarded problem whose optimum reduces to a scalar
  minimisation over the switch time, solved here by scipy.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from mpdopt_cli import api
from mpdopt_cli.report.summary import summary_dict
from mpdopt_cli.spec import problem_from_dict

TOL = 1e-9  # solver.constraint_tol of both problems

BALL = {
    "name": "ball",
    "states": ["y", "vy"], "controls": [],
    "parameters": {"g": 9.81, "e": 0.8, "h": 1.3},
    "initial": {"y": "h", "vy": 0},
    "phases": [
        {"name": "fall", "duration": 0.3, "steps": 6, "duration_bounds": [0.05, 2.0],
         "guard": "y", "dynamics": {"y": "vy", "vy": "-g"}},
        {"name": "rise", "duration": 0.4, "steps": 5, "reset": {"vy": "-e*vy"},
         "dynamics": {"y": "vy", "vy": "-g"}},
    ],
    "solver": {"backend": "numpy", "constraint_tol": TOL},
}


def test_bouncing_ball_impact_time_and_rebound():
    """Impact at t* = sqrt(2h/g) with vy⁻ = -g t*, then vy⁺ = e g t*.

    Tolerance.  For y'' = -g the RK4 map is exact (the motion is a
    polynomial of degree 2 in t and RK4 integrates dx/dt = A x + b with
    A² = 0 without truncation error), so every node state lies on the exact
    trajectory up to round-off, whatever the step.  The only error left is
    the guard's: the solver accepts |y(T)| <= constraint_tol, and near the
    impact y(T) = vy(t*) (T - t*) + O((T - t*)²), so
    |T - t*| <= constraint_tol / (g t*); the rebound then errs by
    e g |T - t*| and the state after it by the same amount per unit time.
    """
    res = api.solve(problem_from_dict(BALL))
    assert res.converged
    g, e, h = 9.81, 0.8, 1.3
    t_star = math.sqrt(2 * h / g)
    dT = TOL / (g * t_star) + 1e-13
    T = res.durations[0]
    assert abs(T - t_star) <= dT, (T, t_star)
    # the two rows of the switch: x⁻, then R(x⁻)
    switch = np.flatnonzero(np.diff(res.phase_index))[0]
    y_minus, vy_minus = res.x[switch]
    y_plus, vy_plus = res.x[switch + 1]
    assert res.t[switch] == res.t[switch + 1] == T
    assert abs(y_minus) <= TOL and y_plus == y_minus
    assert abs(vy_minus + g * t_star) <= g * dT + 1e-12
    assert abs(vy_plus - e * g * t_star) <= e * g * dT + 1e-12
    assert vy_plus == pytest.approx(-e * vy_minus, rel=1e-15)
    # the rise follows the closed form from the exact rebound
    after = res.phase_index == 1
    s = res.t[after] - T
    v0 = e * g * t_star
    assert np.max(np.abs(res.x[after, 0] - (v0 * s - g * s ** 2 / 2))) <= 2 * dT * v0 + 1e-12
    assert res.constraint_violation <= TOL
    kinds = {c["name"]: c["kind"] for c in res.constraints}
    assert kinds == {"fall.guard": "guard", "fall.guard_nonneg": "path"}


# x' = u from x(0) = 1 until the guard x = 0 (time T, a decision), a jump
# x⁺ = x⁻ + a t at the switch time t = T, then x' = u for 1 s towards xt.
W, A, XT, Q = 0.5, 0.8, 2.0, 4.0
ONE_D = {
    "name": "one-d-guard",
    "states": ["x"], "controls": ["u"],
    "parameters": {"a": A, "xt": XT, "q": Q},
    "initial": {"x": 1.0},
    "time_weight": W,
    "phases": [
        {"name": "reach", "duration": 0.8, "steps": 4, "duration_bounds": [0.2, 5.0],
         "guard": "x", "dynamics": {"x": "u"}, "cost": {"Qu": 1.0}},
        {"name": "after", "duration": 1.0, "steps": 4, "reset": {"x": "x + a*t"},
         "dynamics": {"x": "u"}, "cost": {"Qu": 1.0, "terminal": "q/2*(x - xt)**2"}},
    ],
    "solver": {"method": "lbfgs", "backend": "numpy", "constraint_tol": TOL, "gtol": 1e-10,
               "max_iter": 2000},
}


def _reduced_cost(T: float) -> float:
    """J as a function of the switch time alone.

    Phase 1: least ∫ u²/2 moving x by -1 in time T is u = -1/T, cost 1/(2T).
    Phase 2 from x0 = a T: least u²/2 + q/2 (x0 + u - xt)² is at
    u = q (xt - x0) / (1 + q), cost q (xt - x0)² / (2 (1 + q)).  With u held
    on each step both are also the discrete optima (constant u is exact for
    x' = u under RK4), so this is the discrete problem's J, plus W T from the
    time weight (phase 2's fixed second adds a constant W).
    """
    x0 = A * T
    return 1 / (2 * T) + Q * (XT - x0) ** 2 / (2 * (1 + Q)) + W * (T + 1.0)


def test_guarded_optimum_matches_scalar_minimisation():
    ref = minimize_scalar(_reduced_cost, bounds=(0.2, 5.0), method="bounded",
                          options={"xatol": 1e-12})
    res = api.solve(problem_from_dict(ONE_D))
    assert res.converged, res.message
    # J is stationary in T at the optimum, so J agrees to the accepted
    # violation times the multiplier (O(1) here) and T to about its square root.
    assert res.cost == pytest.approx(ref.fun, abs=1e-7)
    assert res.durations[0] == pytest.approx(ref.x, abs=1e-4)
    phases = summary_dict(res)["phases"]
    assert abs(phases[0]["guard"]["value"]) <= TOL and "guard" not in phases[1]
