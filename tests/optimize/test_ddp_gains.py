"""ddp's feedback gains: u = u_plan + K (x - x_plan) between two plans.

On a linear-quadratic problem the Riccati recursion of the Newton step is
the exact dynamic programme of the discrete problem, so its gains are the
exact sensitivity of the optimal controls to the state: the optimum from
x0 + δ differs from the one from x0 by K_k δx_k at every step k, δx_k the
change of the optimal state there (δx_0 = δ).  The reference is two ddp
solves, the second restarted from the perturbed start state.
"""

import numpy as np
import pytest

from tests.helpers import prepared
from mpdopt_cli.api import solve


def lq_problem():
    """A time-varying LQ problem in two phases (affine dynamics, quadratic cost)."""
    return {
        "name": "lq-gains",
        "states": ["x", "v"],
        "controls": ["u"],
        "initial": {"x": 1.0, "v": 0.0},
        "phases": [
            {"name": "a", "duration": 1.0, "steps": 8,
             "dynamics": {"x": "v", "v": "u*(1 + 0.5*t) - 0.3*v + 0.2*sin(t)"},
             "cost": {"Qx": [1.0, 0.5], "Qu": 0.1},
             "point_constraint": {"f": ["x - 0.2"], "Q": 10.0}},
            {"name": "b", "duration": 0.8, "steps": 6,
             "dynamics": {"x": "v", "v": "u - x"},
             "cost": {"Qx": [[2.0, 0.3], [0.3, 1.0]], "Qu": 0.2},
             "point_constraint": {"f": ["x", "v"], "Q": 100.0}},
        ],
        "solver": {"method": "ddp", "max_iter": 20, "gtol": 1e-12},
    }


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_gains_are_the_sensitivity_of_the_optimum_on_lq(backend):
    prep = prepared(lq_problem(), backend)
    assert prep.quadratic
    base = prep.layout
    r0 = solve(prep)
    assert r0.success and r0.gains is not None
    assert [g.shape for g in r0.gains] == [(8, 1, 2), (6, 1, 2)]
    delta = np.array([0.03, -0.02])
    prep.layout = base.restart(x0=base.backend.x0 + delta)
    r1 = solve(prep, init=r0.w)
    assert r1.success
    K = np.concatenate(r0.gains)
    # the plan's steps: rows of every phase but its last node
    keep = np.concatenate([np.arange(8), 9 + np.arange(6)])
    X0, X1 = r0.x[keep], r1.x[keep]
    du = r1.u[keep] - r0.u[keep]
    predicted = np.einsum("kij,kj->ki", K, X1 - X0)
    assert np.max(np.abs(du)) > 1e-3  # the start moves the optimum
    np.testing.assert_allclose(predicted, du, rtol=0, atol=1e-8 * np.max(np.abs(du)))
    # the first step's gain alone: u0*(x0 + δ) - u0*(x0) = K0 δ
    assert np.max(np.abs(K[0] @ delta - du[0])) <= 1e-8 * np.max(np.abs(du))


def test_gains_are_none_for_a_line_search_method():
    prep = prepared(lq_problem(), "numpy")
    assert solve(prep, method="lbfgs").gains is None


def test_gains_from_an_optimal_start():
    """A warm start at the optimum stops before any step: the gains then come
    from a backward pass at that point (the same exact gains on LQ)."""
    prep = prepared(lq_problem(), "numba")
    r0 = solve(prep)
    r1 = solve(prep, init=r0.w, gtol=1e-8)
    assert r1.nit == 0 and r1.gains is not None
    for a, b in zip(r0.gains, r1.gains):
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12 * np.max(np.abs(a)))
