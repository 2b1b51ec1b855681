"""J alone (``Backend.cost``), and J with its gradient: a trajectory that blows up
is never a finite J."""

import numpy as np
import pytest

from tests.helpers import prepared

# Phase 1 blows up (x' = x², x(0) = 2: at t = 0.5); phase 2 holds x (x' = 0)
# and J is ½ ∫ u² only, finite whatever x does: only the states tell.
BLOWS_UP = {
    "name": "blow",
    "states": ["x"],
    "controls": ["u"],
    "initial": {"x": 2.0},
    "phases": [
        {"name": "wild", "duration": 1.0, "steps": 40, "dynamics": {"x": "x**2 + 0*u"},
         "cost": {"Qu": 1}},
        {"name": "still", "duration": 1.0, "steps": 10, "dynamics": {"x": "0*x + 0*u"},
         "cost": {"Qu": 1}},
    ],
}


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_cost_of_a_blow_up_is_infinite_and_of_a_calm_run_finite(backend):
    prep = prepared(BLOWS_UP, backend)
    lay = prep.layout
    w = np.full(lay.size, 0.5)
    assert lay.cost(w) == np.inf
    assert lay.fun(w)[0] == np.inf
    if backend == "numba":
        assert prep.backend.cost_and_gradient(*lay.split(w)) == (np.inf, None, None)
    calm = prepared({**BLOWS_UP, "initial": {"x": 0.1}}, backend)
    # x stays finite from 0.1 (blow-up at t = 10 s): J = ½ 0.5² · 2 s
    assert calm.layout.cost(w) == pytest.approx(0.25, rel=1e-12)
