"""The augmented J's gradient (constraint terms included) against the complex step.

Two phases, with smoothing and bounded controls (the decision vector holds
the controls' node values) and without, the first explicit with an optimised duration
(node times move with it), the second in descriptor form; a state bound, a
time-dependent path constraint on the control state and a hard point
constraint, with multipliers that make some nodes' terms active and leave
others inactive.
"""

import copy

import numpy as np
import pytest

from mpdopt_cli import api
from mpdopt_cli.constraints import measure
from mpdopt_cli.constraints.nodes import excess
from mpdopt_cli.spec import problem_from_dict

PROBLEM = {
    "name": "two-phase-constraints",
    "states": ["x", "v"], "controls": ["u"],
    "parameters": {"m": 1.5, "cap": 0.4},
    "initial": {"x": 0.1, "v": 0.0},
    "smoothing": {"enabled": True, "initial": {"u": 0.2}, "Qv": 1e-2},
    "bounds": {"u": [-5, 5]},
    "state_bounds": {"v": [-0.3, 0.3]},
    "phases": [
        {"name": "push", "duration": 0.6, "steps": 7, "optimize_duration": True,
         "duration_bounds": [0.2, 1.5],
         "dynamics": {"x": "v", "v": "u - 0.3*sin(x)"},
         "cost": {"Qx": [1, 0.1], "Qu": 0.5},
         "point_constraint": {"f": ["v - 0.2", "x*u"], "Q": [10, 3], "hard": True},
         "path_constraints": [{"expr": "x + 0.1*t*u", "upper": "cap"}]},
        {"name": "coast", "duration": 0.5, "steps": 6,
         "descriptor": {"mass_matrix": [["1", "0"], ["0", "m + 0.1*x**2"]],
                        "rhs": ["v", "u - 0.2*v"]},
         "cost": {"Qx": 0.3, "Qu": 0.1, "terminal": "x**2"},
         "path_constraints": [{"name": "band", "expr": "x*u + 0.2*t", "lower": -0.1,
                               "upper": 0.15}]},
    ],
    "solver": {"method": "lbfgs", "backend": "numpy"},
}


def complex_step(layout, w, eps=1e-30):
    out = np.empty(w.size)
    for k in range(w.size):
        wc = w.astype(complex)
        wc[k] += 1j * eps
        U, T = layout.split(wc)
        ev = layout.backend.evaluate(U, T, layout.p, gradient=False,
                                     node_terms=layout.node_terms)
        out[k] = np.imag(ev.cost) / eps
    return out


@pytest.mark.parametrize("smoothing", [True, False])
def test_augmented_gradient_matches_complex_step(smoothing):
    """With smoothing the constraints see the control states; without, the inputs
    (U_k at node k < N, the last input at node N)."""
    data = copy.deepcopy(PROBLEM)
    data["smoothing"]["enabled"] = smoothing
    prep = api.prepare(problem_from_dict(data))
    layout, hard = prep.layout, prep.hard
    assert layout.node_terms is not None
    rng = np.random.default_rng(3)
    w = layout.initial() + 0.3 * rng.standard_normal(layout.size)
    w[layout.n_controls:] = 0.7  # the optimised duration, inside its bounds
    state = hard.state
    for k, lam in enumerate(state.lam):
        lam[:] = rng.uniform(-2, 2, lam.shape)
        state.penalty[k] = rng.uniform(0.5, 20)
    # both active and inactive nodes among the PHR terms at w
    final = measure(layout, hard.nodes, w)
    active = []
    for k, c in enumerate(hard.constraints):
        y = final.g[k] / state.scale[k] + state.lam[k] / state.penalty[k]
        active.append(excess(y, c.lower / state.scale[k], c.upper / state.scale[k]) != 0)
    active = np.concatenate(active)
    assert active.any() and not active.all()

    J, g = layout.fun(w)
    cs = complex_step(layout, w)
    assert np.max(np.abs(g - cs)) <= 1e-9 * max(1.0, np.max(np.abs(cs))), np.abs(g - cs).max()
    # the augmented terms are in J: without the hook J differs
    hook, layout.node_terms = layout.node_terms, None
    try:
        assert abs(layout.fun(w)[0] - J) > 1e-6
    finally:
        layout.node_terms = hook
