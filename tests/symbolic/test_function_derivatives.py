"""Every whitelisted function works with every method on both backends.

Each function's derivatives must be printable to every order the methods
use (ddp's stagewise Hessians, newton-cg's complex-step Hessian products),
and right: the adjoint gradient is checked against central differences, and
the methods' answers against one another and against scipy's BFGS on the
cost alone.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize as scipy_minimize

from tests.helpers import prepared
from mpdopt_cli import api
from mpdopt_cli.symbolic.functions import FUNCTIONS

#: One use of each function, arguments kept inside its domain and (abs) away
#: from its kink along the whole trajectory.
USES = {
    "sin": "sin(x)", "cos": "cos(y)", "tan": "tan(0.3*x)",
    "asin": "asin(0.3*tanh(x))", "acos": "acos(0.3*tanh(y))", "atan": "atan(x)",
    "atan2": "atan2(y, 2 + x**2)", "sinh": "sinh(0.3*x)", "cosh": "cosh(0.3*y)",
    "tanh": "tanh(y)", "exp": "exp(-y**2)", "log": "log(2 + x**2)",
    "sqrt": "sqrt(1 + y**2)", "abs": "abs(y - 3)",
}


def test_every_function_is_used():
    assert set(USES) == set(FUNCTIONS)


def problem(uses: list[str], steps: int = 8) -> dict:
    """x' = y, y' = a + 0.1 Σ uses, J = ∫ a² + x² + 0.1 Σ uses (+ abs(a - 2)) dt."""
    extra = " + ".join(f"0.1*{u}" for u in uses)
    return {
        "name": "functions",
        "states": ["x", "y"],
        "controls": ["a"],
        "initial": {"x": 0.5, "y": -0.3},
        "phases": [{
            "name": "p", "duration": 1.0, "steps": steps,
            "dynamics": {"x": "y", "y": f"a - 0.2*y + {extra}"},
            "cost": {"running": f"a**2 + x**2 + y**2 + {extra} + 0.3*abs(a - 2)",
                     "terminal": "x**2 + y**2"},
        }],
    }


@pytest.mark.parametrize("name", sorted(USES))
def test_gradient_matches_central_differences(name):
    prep = prepared(problem([USES[name]]), "numpy")
    layout = prep.layout
    w = np.random.default_rng(1).uniform(-0.5, 0.5, layout.size)
    _, g = layout.fun(w)
    h = 1e-6
    fd = np.array([(layout.cost(w + h * e) - layout.cost(w - h * e)) / (2 * h)
                   for e in np.eye(w.size)])
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("name", sorted(USES))
def test_hessian_product_matches_differences_of_the_gradient(name):
    """newton-cg's complex-step H p goes through each function analytically."""
    prep = prepared(problem([USES[name]]), "numpy")
    layout = prep.layout
    rng = np.random.default_rng(2)
    w, p = rng.uniform(-0.5, 0.5, layout.size), rng.standard_normal(layout.size)
    h = 1e-6
    fd = (layout.fun(w + h * p)[1] - layout.fun(w - h * p)[1]) / (2 * h)
    np.testing.assert_allclose(layout.hessp(w, p), fd, rtol=1e-5, atol=1e-7)


@pytest.fixture(scope="module")
def reference_optimum():
    """scipy's BFGS on the cost alone (its own finite differences)."""
    prep = prepared(problem(list(USES.values())), "numpy")
    res = scipy_minimize(prep.layout.cost, prep.layout.initial(), method="BFGS",
                         options={"gtol": 1e-9})
    return res.fun


@pytest.mark.parametrize("backend", ["numpy", "numba"])
@pytest.mark.parametrize("method", ["sd", "cg", "lbfgs", "newton-cg", "ddp"])
def test_each_method_solves_with_every_function(method, backend, reference_optimum):
    data = problem(list(USES.values()))
    data["solver"] = {"max_iter": 5000}
    result = api.solve(prepared(data, backend), method=method)
    assert result.status == 0, result.message
    assert result.cost == pytest.approx(reference_optimum, rel=1e-7)


@pytest.mark.parametrize("method", ["ddp", "lbfgs"])
def test_abs_at_its_kink_is_not_a_crash(method):
    """``running = "abs(a)"``: the minimum sits on the kink; every method
    compiles and returns a finite answer no worse than the start (no traceback)."""
    data = problem(["sin(x)"])
    data["phases"][0]["cost"]["running"] = "abs(a) + abs(x)"
    data["solver"] = {"max_iter": 200}
    prep = prepared(data, "numba")
    start = prep.layout.cost(prep.layout.initial())
    result = api.solve(prep, method=method)
    assert np.isfinite(result.cost) and result.cost <= start
