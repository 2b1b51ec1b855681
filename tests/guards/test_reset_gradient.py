"""The gradient through resets and a guard against the complex step, on both backends.

A tiny 2-state, 1-control model in three phases: the first ends at a guard
(its duration a decision variable, the guard's equality and g >= 0 as node
terms of the augmented J), the second starts with a time-dependent reset
that mixes the states and has an optimised duration, the third starts with
another reset.  With smoothing the control state must pass the switches
unchanged.  The complex step differentiates the J the backend computes
(node terms included), so a missing R_xᵀ, R_t or switch-time term shows.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from mpdopt_cli import api
from mpdopt_cli.spec import problem_from_dict

DYN = {"y": "vy", "vy": "u - g - 0.1*vy*y"}

PROBLEM = {
    "name": "reset-gradient",
    "states": ["y", "vy"], "controls": ["u"],
    "parameters": {"g": 2.0, "e": 0.7},
    "initial": {"y": 1.0, "vy": 0.3},
    "phases": [
        {"name": "fall", "duration": 0.9, "steps": 5, "duration_bounds": [0.2, 2.0],
         "guard": "y + 0.05*t", "dynamics": DYN,
         "cost": {"Qx": [0.2, 0.1], "Qu": 0.5, "running": "0.1*sin(t)*u*y"}},
        {"name": "rise", "duration": 0.6, "steps": 4, "optimize_duration": True,
         "duration_bounds": [0.1, 2.0],
         "reset": {"vy": "-e*vy + 0.3*sin(t)*y + 0.1*t", "y": "y + 0.2*t*vy**2"},
         "dynamics": DYN, "cost": {"Qu": 0.3, "terminal": "y**2*vy"}},
        {"name": "last", "duration": 0.5, "steps": 3,
         "reset": {"y": "y*cos(t) - 0.1*vy"},
         "dynamics": {"y": "vy", "vy": "u*cos(t) - g"},
         "cost": {"Qx": 0.4, "Qu": 0.2, "terminal": "(y - 0.3)**2"}},
    ],
    "solver": {"method": "lbfgs", "backend": "numpy"},
}


def _prepared(smoothing: bool, backend: str):
    data = copy.deepcopy(PROBLEM)
    data["solver"]["backend"] = backend
    if smoothing:
        data["smoothing"] = {"enabled": True, "initial": {"u": 0.2}, "Qv": 0.05}
    return api.prepare(problem_from_dict(data))


def _point(prep, seed=1):
    layout = prep.layout
    rng = np.random.default_rng(seed)
    w = layout.initial() + 0.4 * rng.standard_normal(layout.size)
    w[layout.n_controls:] = [0.8, 0.55]  # the two decision durations, inside their bounds
    state = prep.hard.state
    for k, lam in enumerate(state.lam):  # multipliers that make the node terms matter
        lam[:] = rng.uniform(-1, 1, lam.shape)
        state.penalty[k] = rng.uniform(1, 10)
    return w


def _complex_step(layout, w, eps=1e-30):
    out = np.empty(w.size)
    for k in range(w.size):
        wc = w.astype(complex)
        wc[k] += 1j * eps
        U, T = layout.split(wc)
        ev = layout.backend.evaluate(U, T, layout.p, gradient=False,
                                     node_terms=layout.node_terms)
        out[k] = np.imag(ev.cost) / eps
    return out


@pytest.mark.parametrize("smoothing", [False, True], ids=["plain", "smoothing"])
def test_gradient_through_resets_matches_complex_step(smoothing):
    prep = _prepared(smoothing, "numpy")
    layout = prep.layout
    assert layout.optimised_phases == [0, 1] and layout.node_terms is not None
    w = _point(prep)
    J, g = layout.fun(w)
    cs = _complex_step(layout, w)
    assert np.isfinite(J)
    assert np.max(np.abs(g - cs)) <= 1e-10 * max(1.0, np.max(np.abs(cs))), np.abs(g - cs).max()
    # the durations' entries (the switch times move every later reset) are not trivial
    assert np.all(np.abs(cs[layout.n_controls:]) > 1e-3)


def test_reset_is_applied_and_control_states_continuous():
    """x_start of a reset phase is R(x⁻, t_s); with smoothing u passes unchanged."""
    prep = _prepared(True, "numpy")
    w = _point(prep)
    U, T = prep.layout.split(w)
    ev = prep.backend.evaluate(U, T, gradient=False)
    e, t_s = 0.7, T[0]
    (y, vy, u) = ev.states[0][-1]
    y1, vy1, u1 = ev.states[1][0]
    assert vy1 == pytest.approx(-e * vy + 0.3 * np.sin(t_s) * y + 0.1 * t_s, rel=1e-14)
    assert y1 == pytest.approx(y + 0.2 * t_s * vy ** 2, rel=1e-14)
    assert u1 == u


@pytest.mark.parametrize("smoothing", [False, True], ids=["plain", "smoothing"])
def test_numba_matches_numpy_through_resets(smoothing):
    """The fused sweep (no node terms) and the per-phase path (with them) against numpy."""
    pytest.importorskip("numba")
    ref, fast = _prepared(smoothing, "numpy"), _prepared(smoothing, "numba")
    w = _point(ref)
    _point(fast)  # the same multipliers (same seed)
    J0, g0 = ref.layout.fun(w)
    J1, g1 = fast.layout.fun(w)
    assert abs(J1 - J0) <= 1e-12 * abs(J0)
    assert np.max(np.abs(g1 - g0)) <= 1e-11 * np.max(np.abs(g0))
    # the fused sweep, without the hook
    U, T = ref.layout.split(w)
    e0 = ref.backend.evaluate(U, T)
    e1 = fast.backend.evaluate(U, T)
    assert abs(e1.cost - e0.cost) <= 1e-12 * abs(e0.cost)
    for a, b in zip(e0.grad_u, e1.grad_u):
        assert np.max(np.abs(a - b)) <= 1e-11 * max(1.0, np.max(np.abs(a)))
    assert np.max(np.abs(e1.grad_T - e0.grad_T)) <= 1e-11 * np.max(np.abs(e0.grad_T))
    Jc, gc, gT = fast.backend.cost_and_gradient(U, T)
    assert abs(Jc - e0.cost) <= 1e-12 * abs(e0.cost)
    assert np.max(np.abs(gT - e0.grad_T)) <= 1e-11 * np.max(np.abs(e0.grad_T))
    assert fast.backend.cost(U, T) == pytest.approx(e0.cost, rel=1e-12)


def test_auto_picks_ddp_through_resets():
    """A reset without a guard (no node terms): the stagewise Newton method passes
    the switch through the reset (its exact first and second derivatives), so
    "auto" runs it."""
    from mpdopt_cli.ddp import method as ddp

    data = copy.deepcopy(PROBLEM)
    data["phases"][0].pop("guard")
    data["phases"][0]["optimize_duration"] = False
    data["phases"][1]["optimize_duration"] = False
    data["solver"]["method"] = "auto"
    prep = api.prepare(problem_from_dict(data))
    assert prep.layout.node_terms is None
    assert ddp.applicable(prep.layout) is None
    assert prep.method == "ddp"
