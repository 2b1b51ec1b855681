"""The stagewise Newton method (ddp) across a phase switch with a reset.

A 2-state, 1-control model in two phases; the second starts at a reset that
mixes the states, is nonlinear in them and depends on the switch time, so
R_x, R_t and the reset's curvature λ⁺ᵀ∇²R all enter the Newton model.  The
references are independent of the stagewise kernels: the numpy backend's
adjoint gradient and its complex-step Hessian-vector products (the Newton
step −(H + δI)⁻¹g of the discrete J), and L-BFGS on the same problem (the
optimum).  The problems are prepared on the numpy backend; the two
stagewise modules (fixed durations, durations as states) are compiled once
and shared with tests/optimize/test_ddp_guards.py (the same expressions).
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from mpdopt_cli import api, solve
from mpdopt_cli.ddp import method as ddp
from mpdopt_cli.spec import problem_from_dict

DYN = {"y": "vy", "vy": "u - g - 0.1*vy*y"}

#: Two phases, the second through a state-mixing, time-dependent reset.
PROBLEM = {
    "name": "ddp-reset",
    "states": ["y", "vy"], "controls": ["u"],
    "parameters": {"g": 2.0, "e": 0.7},
    "initial": {"y": 1.0, "vy": 0.3},
    "phases": [
        {"name": "a", "duration": 0.9, "steps": 5, "dynamics": DYN,
         "cost": {"Qx": [0.2, 0.1], "Qu": 0.5, "running": "0.1*sin(t)*u*y"}},
        {"name": "b", "duration": 0.6, "steps": 4,
         "reset": {"vy": "-e*vy + 0.3*sin(t)*y + 0.1*t", "y": "y + 0.2*t*vy**2"},
         "dynamics": DYN,
         "cost": {"Qu": 0.3, "terminal": "(y - 0.3)**2 + 0.2*vy**2 + 0.1*y*vy"}},
    ],
    "solver": {"method": "ddp", "backend": "numpy"},
}


def problem(durations: bool = False) -> dict:
    """The problem; with ``durations`` both phase durations are decisions."""
    data = copy.deepcopy(PROBLEM)
    if durations:
        data["phases"][0].update(optimize_duration=True, duration_bounds=[0.3, 2.0])
        data["phases"][1].update(optimize_duration=True, duration_bounds=[0.2, 2.0])
        data["time_weight"] = 0.1
    return data


def nominal(layout, w):
    """The kernels' rollout at w (zero gains), their J and their gradient of J.

    With node terms (hard constraints) their cost, seeds and second
    derivatives are added as the method adds them.
    """
    kern = ddp.stagewise_for(layout)
    dur = ddp._Durations(layout, None)
    nc, n, m = layout.n_controls, layout.model.n, layout.m
    U = np.ascontiguousarray(w[:nc].reshape(-1, m))
    z = w[nc:].copy()
    T = dur.T(z)
    X = np.zeros((kern.nodes, n))
    kern.kff[:] = 0.0
    kern.Kfb[:] = 0.0
    inf = np.full(m, np.inf)
    p = np.ascontiguousarray(layout.p, float)
    J = kern.rollout(U.copy(), X, 0.0, T, p, -inf, inf, U, X)
    if layout.node_terms is None:
        gu = kern.data(U, X, T, p)
    else:
        terms = ddp._NodeTerms(layout, kern)
        J += terms.cost(X, U, T, p)
        gu = terms.data(U, X, T, p)
    gz = np.zeros(0)
    JT = None
    if dur.nz:
        gT = kern.g_aug[:, n:].sum(axis=0) + kern.time_weight
        JT = dur.jacobian(z, gT)
        gz = JT.T @ gT
    return kern, dur, U, X, z, JT, J, np.concatenate([gu.reshape(-1), gz])


def dense_hessian(layout, w):
    """The Hessian of the discrete J from complex-step H·p (numpy backend)."""
    H = np.array([layout.hessp(w, e) for e in np.eye(layout.size)])
    return 0.5 * (H + H.T)


def newton_pair(layout, w):
    """(the recursion's step, −(H + δD)⁻¹g), with D the identity on the controls.

    ddp shifts the controls' block of every stage Hessian by δ (the Hessian
    of J by δD) where some Q_uu is not positive definite; δ here is the least
    of 0, 1e-3, 1e-2, ... for which none is.  The durations' step is then
    the exact solution of the recursion's reduced model at the start
    (M dz = −r, which ddp shifts where M is not positive definite; the
    elimination is exact whether or not it is).
    """
    kern, dur, U, X, z, JT, _, g = nominal(layout, w)
    inf = np.full(layout.m, np.inf)
    delta = next(d for d in (0.0, *10.0 ** np.arange(-3, 4))
                 if kern.riccati(U, d, -inf, inf)[0])
    Du = np.zeros(layout.size)
    Du[:layout.n_controls] = 1.0
    newton = -np.linalg.solve(dense_hessian(layout, w) + delta * np.diag(Du), g)
    n = layout.model.n
    xi = np.zeros(kern.A.shape[1])
    dz = np.zeros(0)
    if dur.nz:
        M = JT.T @ kern.S0[n:, n:] @ JT
        dz = -np.linalg.solve(M, JT.T @ (kern.s0[n:] + kern.time_weight))
        xi[n:] = JT @ dz
    du = np.zeros_like(U)
    for k in range(len(U)):  # δu_k = k_k + K_k δξ_k on the linearised dynamics
        du[k] = kern.kff[k] + kern.Kfb[k] @ xi
        xi = kern.A[k] @ xi + kern.B[k] @ du[k]
    return np.concatenate([du.reshape(-1), dz]), newton


@pytest.fixture(scope="module")
def fixed():
    return api.prepare(problem_from_dict(problem()))


@pytest.fixture(scope="module")
def timed():
    return api.prepare(problem_from_dict(problem(durations=True)))


def _point(prep):
    """A point away from the optimum; with durations, about the optimum's
    durations (where J is convex enough in them for an unshifted Newton step
    in T: far from them its reduced Hessian is not)."""
    layout = prep.layout
    w = layout.initial()
    if layout.optimised_phases:
        w = solve(prep, method="lbfgs", gtol=1e-6).w
    return w + 0.3 * np.sin(np.arange(layout.size) * 1.1 + 2.0)


@pytest.mark.parametrize("which", ["fixed", "timed"])
def test_rollout_and_gradient_through_the_reset(which, request):
    """The rollout applies the reset (the sweep's J), and the stage kernels'
    adjoint passes the switch through R_xᵀ and R_t (the sweep's gradient)."""
    prep = request.getfixturevalue(which)
    layout = prep.layout
    assert ddp.applicable(layout) is None
    w = _point(prep)
    _, _, _, _, _, _, J, g = nominal(layout, w)
    J_ref, g_ref = layout.fun(w)
    assert J == pytest.approx(J_ref, rel=1e-14)
    assert np.max(np.abs(g - g_ref)) <= 1e-12 * np.max(np.abs(g_ref))


@pytest.mark.parametrize("which", ["fixed", "timed"])
def test_riccati_step_through_the_reset_is_the_newton_step(which, request):
    """One Riccati pass = −(H + δI)⁻¹g with H the complex-step Hessian of J.

    Away from the optimum (so that the reset's curvature, the adjoint-weighted
    λ⁺ᵀ∇²R, is not negligible); 1e-9 relative allows for H's conditioning
    (the dense solve and the recursion agree to ~1e-14 where it is mild).
    """
    prep = request.getfixturevalue(which)
    step, newton = newton_pair(prep.layout, _point(prep))
    assert np.max(np.abs(step - newton)) <= 1e-9 * np.max(np.abs(newton))


def test_reset_curvature_is_in_the_model(fixed):
    """Without the λ⁺ᵀ∇²R term the step is not Newton's (the test above would see it)."""
    from mpdopt_cli.symbolic.compile import second_order_source

    _, active = second_order_source(fixed.layout.model)
    assert active["reset_hess_1"]  # a reset nonlinear in (y, vy, t)


@pytest.mark.parametrize("which", ["fixed", "timed"])
def test_ddp_reaches_the_lbfgs_optimum(which, request):
    prep = request.getfixturevalue(which)
    a = solve(prep, method="ddp", gtol=1e-10, tol=0.0)
    b = solve(prep, method="lbfgs", gtol=1e-10, tol=0.0, max_iter=3000)
    assert a.success and b.success, (a.message, b.message)
    assert a.method == "ddp"
    assert abs(a.cost - b.cost) <= 1e-8 * max(1.0, abs(b.cost)), (a.cost, b.cost)
    assert np.max(np.abs(a.w - b.w)) <= 1e-5
    assert a.nit < b.nit
