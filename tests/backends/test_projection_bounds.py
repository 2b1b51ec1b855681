"""Durations on a bound under a fixed horizon.

Three phases share ``horizon`` through the exact projection T = P(z); at
the optimum one duration sits on its lower bound and one on its upper bound.
The horizon's multiplier belongs to the durations that move: the projected
gradient must vanish there, and the methods must reach the optimum that an
independent solve (scipy's SLSQP on the controls and the durations with
Σ T = horizon as an explicit constraint, values and gradients from the
backend's sweep, not from the layout's chain rule) finds.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize as scipy_minimize

from tests.helpers import prepared
from mpdopt_cli import api
from mpdopt_cli.optimize.bounds import Box

HORIZON, LO, HI = 2.0, 0.2, 1.5


def problem(steps: int = 4) -> dict:
    """A costly unstable phase (pushed to its lower bound, where it starts), a
    cheap stable one (pushed to its upper bound) and one between them."""
    def phase(name, a, weight, duration):
        return {"name": name, "duration": duration, "steps": steps,
                "optimize_duration": True, "duration_bounds": [LO, HI],
                "dynamics": {"x": f"{a}*x + u"},
                "cost": {"running": f"{weight}*(x**2 + u**2) + 0.5*u**2"}}
    return {"name": "durations-on-bounds", "states": ["x"], "controls": ["u"],
            "horizon": HORIZON, "initial": {"x": 1.0},
            "phases": [phase("costly", 0.5, 5.0, LO), phase("cheap", -1.0, 0.2, 0.9),
                       phase("middle", 0.2, 1.0, 0.9)]}


@pytest.fixture(scope="module")
def reference():
    """(J, durations) by SLSQP with the horizon as an explicit constraint."""
    prep = prepared(problem(), "numpy")
    backend, layout = prep.backend, prep.layout
    nc = layout.n_controls

    def fun(v):
        U = [v[layout.offsets[i]:layout.offsets[i + 1]].reshape(-1, 1) for i in range(3)]
        T = v[nc:]
        ev = backend.evaluate(U, T, layout.p, gradient=True)
        grad = np.concatenate([np.concatenate([g.reshape(-1) for g in ev.grad_u]), ev.grad_T])
        return ev.cost, grad

    v0 = np.concatenate([np.zeros(nc), [LO, 0.9, 0.9]])
    res = scipy_minimize(fun, v0, jac=True, method="SLSQP",
                         bounds=[(None, None)] * nc + [(LO, HI)] * 3,
                         constraints=[{"type": "eq", "fun": lambda v: v[nc:].sum() - HORIZON,
                                       "jac": lambda v: np.r_[np.zeros(nc), np.ones(3)]}],
                         options={"ftol": 1e-14, "maxiter": 500})
    assert res.success, res.message
    return res.fun, res.x[nc:]


def test_reference_has_durations_on_both_bounds(reference):
    _, T = reference
    assert T[0] == pytest.approx(LO, abs=1e-8) and T[1] == pytest.approx(HI, abs=1e-8)


def test_projected_gradient_vanishes_at_the_optimum(reference):
    """At the optimum (durations on their bounds, controls optimal for them)
    the layout's projected gradient is zero: the multiplier is the free
    duration's own dJ/dT, not the mean over all three."""
    prep = prepared(problem(), "numpy")
    layout = prep.layout
    _, T = reference
    # the optimal controls for these durations, from a fixed-duration solve
    fixed = problem()
    for ph, d in zip(fixed["phases"], T):
        ph["optimize_duration"] = False
        ph["duration"] = float(d)
    fixed.pop("horizon")
    sol = api.solve(prepared(fixed, "numpy"), method="lbfgs")
    assert sol.status == 0, sol.message
    w = np.concatenate([sol.u[sol.phase_index == i][:-1].reshape(-1) for i in range(3)]
                       + [np.asarray(T, float)])
    w[layout.n_controls:] = [LO, HI, HORIZON - LO - HI]  # exactly on the bounds
    _, g = layout.fun(w)
    lb, ub = layout.bounds(None, None)
    pg = Box(layout.size, (lb, ub)).projected_gradient(w, g)
    assert np.max(np.abs(pg[layout.n_controls:])) < 1e-6
    assert np.max(np.abs(pg)) < 1e-5


@pytest.mark.parametrize("backend", ["numpy", "numba"])
@pytest.mark.parametrize("method", ["lbfgs", "cg"])
def test_line_search_methods_reach_the_optimum(method, backend, reference):
    J, T = reference
    result = api.solve(prepared(problem(), backend), method=method)
    assert result.status == 0, result.message
    assert result.cost == pytest.approx(J, rel=1e-7)
    durations = [ph.t_end - ph.t_start for ph in result.phases]
    np.testing.assert_allclose(durations, T, atol=1e-5)


@pytest.mark.parametrize("backend", ["numba"])
def test_ddp_reaches_the_optimum(backend, reference):
    J, T = reference
    result = api.solve(prepared(problem(), backend), method="ddp")
    assert result.status == 0, result.message
    assert result.cost == pytest.approx(J, rel=1e-7)
