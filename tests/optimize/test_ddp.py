"""The stagewise Newton method: its derivatives, its Newton step, its optima.

References are independent of the stagewise kernels: the complex step of J
on the numpy backend (gradient), the dense Hessian assembled column by
column from the numpy backend's complex-step Hessian-vector products
(Newton step), and L-BFGS on the same problem (bounded optimum).  The
problems are prepared on the numpy backend, so only the method's own
kernels are compiled.
"""

import numpy as np
import pytest

from helpers import complex_step_gradient, prepared, problem_dict, random_w
from mpdopt_cli import solve
from mpdopt_cli.errors import ProblemError
from mpdopt_cli.optimize import ddp

# Every dynamics form and phase layout the method accepts (descriptor form on
# the odd phases only, so the last case mixes both forms).
CASES = [
    dict(phases=1),
    dict(phases=3),
    dict(phases=2, descriptor=True, point_uses_u=False),
    dict(phases=3, descriptor=True, smoothing=True),
]


def _id(case):
    return "-".join(f"{k}={v}" for k, v in case.items())


def _nominal(prep, w):
    """Run the kernels' rollout at w (zero gains): the nominal (U, X, J)."""
    lay = prep.layout
    kern = ddp.stagewise_for(lay)
    U = np.ascontiguousarray(w.reshape(-1, lay.m))
    X = np.zeros((kern.nodes, lay.model.n))
    kern.kff[:] = 0.0
    kern.Kfb[:] = 0.0
    inf = np.full(lay.m, np.inf)
    J = kern.rollout(U.copy(), X, 0.0, lay.durations0, lay.p, -inf, inf, U, X)
    return kern, U, X, J


@pytest.mark.parametrize("case", CASES, ids=_id)
def test_stage_data_gradient_is_the_adjoint_gradient(case):
    prep = prepared(problem_dict(**case))
    w = random_w(prep, seed=3)
    kern, U, X, J = _nominal(prep, w)
    g = kern.data(U, X, prep.layout.durations0, prep.layout.p).reshape(-1)
    ref = complex_step_gradient(prep, w)
    # The rollout integrates with the sweep's arithmetic: the same J.
    assert J == pytest.approx(prep.layout.cost(w), rel=1e-14)
    # Complex step vs. complex-step adjoint: both exact to round-off.
    assert np.max(np.abs(g - ref)) <= 1e-10 * np.max(np.abs(ref))


@pytest.mark.parametrize("case", CASES, ids=_id)
def test_riccati_step_is_the_newton_step(case):
    """δu of the recursion, rolled through the linearised dynamics, is -H⁻¹g.

    Taken near the optimum (where H is positive definite, so δ = 0): the
    linear solve of a well-conditioned dense system agrees to ~1e-12; 1e-7
    relative allows for H's condition number (~1e4 here).
    """
    prep = prepared(problem_dict(**case))
    lay = prep.layout
    opt = solve(prep, method="lbfgs", continuation=[])
    w = opt.w + 0.05 * np.random.default_rng(1).standard_normal(lay.size)
    kern, U, X, _ = _nominal(prep, w)
    g = kern.data(U, X, lay.durations0, lay.p).reshape(-1)
    inf = np.full(lay.m, np.inf)
    ok, d1, d2 = kern.riccati(U, 0.0, -inf, inf)
    assert ok
    dx = np.zeros(lay.model.n)
    du = np.zeros_like(U)
    for k in range(len(U)):
        du[k] = kern.kff[k] + kern.Kfb[k] @ dx
        dx = kern.A[k] @ dx + kern.B[k] @ du[k]
    H = np.array([lay.hessp(w, e) for e in np.eye(lay.size)])
    newton = -np.linalg.solve(0.5 * (H + H.T), g)
    assert np.max(np.abs(du.reshape(-1) - newton)) <= 1e-7 * np.max(np.abs(newton))
    # The model's predicted change at α = 1 is its minimum, -½ gᵀH⁻¹g.
    assert d1 + d2 == pytest.approx(0.5 * g @ newton, rel=1e-7)


def test_linear_quadratic_problem_in_one_newton_step():
    """J is quadratic in U: one exact Newton step lands on the optimum."""
    from test_lq_optimum import _affine_rk4, _problem

    H, g, c = _affine_rk4()
    u_star = np.linalg.solve(H, -g)
    problem = _problem("ddp")
    problem.solver.continuation = []
    res = solve(problem)
    assert res.success, res.message
    assert res.nit == 1
    assert np.max(np.abs(res.w - u_star)) <= 1e-8 * np.max(np.abs(u_star))


@pytest.mark.parametrize("descriptor", [False, True])
def test_bounded_optimum_matches_lbfgs(descriptor):
    """Bounds held at every step, and the same optimum as the projected L-BFGS.

    Both runs converge to gtol = 1e-10 on a problem whose bound is active on
    part of the horizon; 1e-9 relative on J and 1e-5 on u allow for the
    flat directions the two stop in differently.
    """
    data = problem_dict(2, descriptor=descriptor, bounded=True)
    data["bounds"] = {"u": [-0.6, 0.6]}
    data["solver"] = {"tol": 0.0, "gtol": 1e-10, "max_iter": 3000}
    prep = prepared(data)
    a = solve(prep, method="ddp")
    b = solve(prep, method="lbfgs")
    assert a.success and b.success, (a.message, b.message)
    assert a.w.min() >= -0.6 and a.w.max() <= 0.6
    assert np.mean(np.abs(a.w) == 0.6) > 0.1  # the bound is active somewhere
    assert a.cost == pytest.approx(b.cost, rel=1e-9)
    assert np.max(np.abs(a.w - b.w)) <= 1e-5


@pytest.mark.parametrize("case,why", [
    (dict(phases=2, optimize_duration=True), "durations"),
    (dict(phases=2, smoothing=True, bounded=True), "node values"),
])
def test_refuses_what_it_does_not_cover(case, why):
    prep = prepared(problem_dict(**case))
    with pytest.raises(ProblemError, match=why) as err:
        solve(prep, method="ddp")
    assert err.value.path == "solver.method"
    # "auto" falls back to L-BFGS there.
    assert solve(prep, method="auto", max_iter=5).method == "lbfgs"


def test_callback_sees_every_iteration_and_can_stop_it():
    prep = prepared(problem_dict(3))
    seen = []

    def callback(state):
        seen.append((state.nit, state.fun))
        if state.nit == 2:
            raise StopIteration

    res = solve(prep, method="ddp", continuation=[], callback=callback)
    assert [s[0] for s in seen] == [1, 2]
    assert res.status == 3 and res.nit == 2
    assert seen[-1][1] == pytest.approx(res.cost, rel=1e-12)
