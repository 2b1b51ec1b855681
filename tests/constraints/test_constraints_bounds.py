"""State bounds and two-sided path constraints against SLSQP on the same discrete problem.

The reference (``constraint_reference``) builds section 2's discrete J and
node states of a linear double integrator by numpy linear algebra; scipy's
SLSQP then solves the constrained problem on them, with no part of mpdopt.
"""

import numpy as np
import pytest
from scipy.optimize import minimize

from tests.constraints.constraint_reference import DiscreteDoubleIntegrator
from mpdopt_cli import api
from mpdopt_cli.spec import problem_from_dict

N = 20
XMAX = 1 / 9


def _slsqp(ref, eq, ineq):
    res = minimize(ref.cost, np.zeros(ref.N), jac=ref.gradient, method="SLSQP",
                   constraints=[{"type": "eq", "fun": eq}, {"type": "ineq", "fun": ineq}],
                   options={"ftol": 1e-15, "maxiter": 500})
    assert res.success, res.message
    return res.x


def bryson_denham(method: str) -> dict:
    """x(0) = 0, v(0) = 1, x(1) = 0, v(1) = -1, x <= 1/9, J = ½∫u²."""
    return {
        "name": "bryson-denham",
        "states": ["x", "v"], "controls": ["u"],
        "initial": {"x": 0, "v": 1},
        "state_bounds": {"x": [-np.inf, XMAX]},
        "phases": [{
            "duration": 1.0, "steps": N,
            "dynamics": {"x": "v", "v": "u"},
            "cost": {"Qu": 1.0},
            "point_constraint": {"f": ["x", "v + 1"], "Q": 1e2, "hard": True},
        }],
        "solver": {"method": method, "backend": "numpy", "constraint_tol": 1e-8},
    }


@pytest.fixture(scope="module")
def bryson_denham_reference():
    ref = DiscreteDoubleIntegrator(1.0, N, [0, 1], np.zeros((2, 2)), 1.0)
    U = _slsqp(ref, lambda U: ref.states(U)[-1] - [0.0, -1.0],
               lambda U: XMAX - ref.states(U)[1:, 0])
    assert np.max(ref.states(U)[:, 0]) <= XMAX + 1e-9
    return ref, U


@pytest.mark.parametrize("method", ["lbfgs", "cg"])
def test_state_bound_matches_slsqp(method, bryson_denham_reference):
    ref, U_ref = bryson_denham_reference
    result = api.solve(problem_from_dict(bryson_denham(method)))
    assert result.success, result.message
    assert abs(result.cost - ref.cost(U_ref)) < 1e-6, (result.cost, ref.cost(U_ref))
    assert np.max(np.abs(result.u[:-1, 0] - U_ref)) < 1e-5
    assert np.max(result.x[:, 0]) <= XMAX + 1e-6
    entry = {e["name"]: e for e in result.constraints}["state_bounds.x"]
    assert entry["kind"] == "state_bound" and entry["state"] == "x"
    assert entry["max_violation"] <= 1e-6
    assert entry["active_nodes"] >= 1
    # the bound binds: the discrete J is above the unconstrained one
    assert result.cost > ref.cost(ref.kkt_terminal([0.0, -1.0])[0]) + 1e-3
    assert result.constraint_state_bounds == {"x": (-np.inf, XMAX)}


def test_two_sided_path_constraint_matches_slsqp():
    """lower <= v + 0.05 u <= upper at every node (the last node repeats the last control),
    with a running cost -40x pushing the motion out and back so both bounds bind."""
    low, high = -0.2, 0.25
    data = {
        "name": "path-two-sided",
        "states": ["x", "v"], "controls": ["u"],
        "initial": {"x": 0, "v": 0},
        "phases": [{
            "duration": 1.0, "steps": N,
            "dynamics": {"x": "v", "v": "u"},
            "cost": {"Qu": 1.0, "running": "-40*x"},
            "point_constraint": {"f": ["x", "v"], "Q": 1e2, "hard": True},
            "path_constraints": [{"name": "speed", "expr": "v + 0.05*u",
                                  "lower": low, "upper": "2*high"}],
        }],
        "parameters": {"high": high / 2},
        "solver": {"method": "lbfgs", "backend": "numpy", "constraint_tol": 1e-9,
                   "gtol": 1e-10},
    }
    ref = DiscreteDoubleIntegrator(1.0, N, [0, 0], np.zeros((2, 2)), 1.0, qx=[-40.0, 0.0])

    def g(U):
        return ref.states(U)[:, 1] + 0.05 * ref.node_controls(U)

    U_ref = _slsqp(ref, lambda U: ref.states(U)[-1],
                   lambda U: np.concatenate([high - g(U), g(U) - low]))
    result = api.solve(problem_from_dict(data))
    assert result.success, result.message
    assert abs(result.cost - ref.cost(U_ref)) < 1e-6, (result.cost, ref.cost(U_ref))
    assert np.max(np.abs(result.u[:-1, 0] - U_ref)) < 1e-5
    entry = result.constraints[0]
    assert entry["name"] == "speed" and entry["kind"] == "path"
    assert (entry["lower"], entry["upper"]) == (low, high)
    assert np.min(entry["g"]) >= low - 1e-6 and np.max(entry["g"]) <= high + 1e-6
    # both sides bind: multipliers of both signs (J per unit of g)
    assert entry["multiplier"].max() > 1e-3 and entry["multiplier"].min() < -1e-3


@pytest.mark.parametrize("steps", [30, 60])
def test_bryson_denham_against_its_continuous_optimum(steps):
    """J_N - J* = 9 h² to leading order, J* = 4/(9l) = 4 for l = 1/9.

    The continuous optimum (Bryson, Denham & Dreyfus 1963) has u* linear,
    of slope 2/(9l²) = 18, on the entry and exit arcs [0, 3l] and [1 - 3l, 1]
    and 0 on the bound.  RK4 is exact for x'' = u with u held on a step, so
    the only mesh error is the control's: the discrete optimum is the
    least-norm piecewise-constant control meeting the same linear
    conditions, and its J exceeds J* by ½‖u* - ū‖², ū the step averages of
    u*: ½ · 18² · h²/12 over the arcs' length 6l = 2/3, i.e. 9 h².  With
    N = 30 and 60 the arcs' ends lie on nodes; the measured (J_N - 4) N² is
    9.045 and 9.011 (the next term is O(h³)).
    """
    problem = bryson_denham("auto")
    problem["phases"][0]["steps"] = steps
    result = api.solve(problem_from_dict(problem))
    assert result.success, result.message
    h = 1.0 / steps
    assert abs((result.cost - 4.0) / h**2 - 9.0) < 0.3, result.cost
    assert np.max(result.x[:, 0]) <= XMAX + 1e-8
