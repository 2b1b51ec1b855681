"""Which models have an exactly quadratic discrete J (symbolic/structure.py).

Each case changes one thing of a linear-quadratic problem; the answer is
known from the definition: f affine in (x, u), residual affine, costs with
constant Hessians, no optimised duration.
"""

import pytest

from mpdopt_cli.spec import problem_from_dict
from mpdopt_cli.symbolic import build_model
from mpdopt_cli.symbolic.structure import linear_quadratic


def _model(dynamics=None, running=None, residual=None, mass=None, **phase):
    ph = {"duration": 1.0, "steps": 5, "cost": {"Qx": [1.0, 1.0], "Qu": 0.1},
          "point_constraint": {"f": residual or ["x - 1", "v"], "Q": 100.0}, **phase}
    dyn = dynamics or {"x": "v", "v": "u - 0.3*v + sin(t)"}
    if mass is None:
        ph["dynamics"] = dyn
    else:
        ph["descriptor"] = {"mass_matrix": mass, "rhs": [dyn["x"], dyn["v"]]}
    if running is not None:
        ph["cost"]["running"] = running
    return build_model(problem_from_dict({
        "name": "lq", "states": ["x", "v"], "controls": ["u"],
        "initial": {"x": 0.0, "v": 0.0}, "phases": [ph]}))


@pytest.mark.parametrize("kwargs, expected", [
    ({}, True),
    ({"dynamics": {"x": "v", "v": "cos(t)*u - x"}}, True),          # time-varying, still affine
    ({"running": "x*v + 2*u*t"}, True),                             # quadratic plus linear
    ({"mass": [["1", "0"], ["0", "2"]]}, True),                     # constant E
    ({"dynamics": {"x": "v", "v": "u - sin(x)"}}, False),           # nonlinear f
    ({"dynamics": {"x": "v", "v": "u*v"}}, False),                  # bilinear f
    ({"mass": [["1", "0"], ["0", "2 + x**2"]]}, False),             # E(x): E⁻¹N not affine
    ({"running": "x**4"}, False),                                   # non-quadratic cost
    ({"residual": ["x**2 - 1", "v"]}, False),                       # non-affine residual
    ({"optimize_duration": True, "duration_bounds": [0.5, 2.0]}, False),
    ({"running": "abs(u)"}, False),                                 # kinked: zero Hessian, not quadratic
    ({"residual": ["abs(x - 1)", "v"]}, False),                     # kinked residual
])
def test_linear_quadratic(kwargs, expected):
    assert linear_quadratic(_model(**kwargs)) is expected
