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

from tests.backends.reference_kernels import reference_module
from tests.helpers import complex_step_gradient, prepared, problem_dict, random_w
from mpdopt_cli import prepare, solve
from mpdopt_cli.errors import ProblemError
from mpdopt_cli.ddp import method as ddp

# Every dynamics form and phase layout the method accepts (descriptor form on
# the odd phases only, so the last case mixes both forms).
CASES = [
    dict(phases=3),
    dict(phases=2, descriptor=True, point_uses_u=False),
    dict(phases=3, descriptor=True, smoothing=True),
    dict(phases=2, smoothing=True, optimize_duration=True),
    # durations projected onto a fixed horizon, the first one at its bound
    dict(phases=3, descriptor=True, optimize_duration=True, horizon=True),
]


def _id(case):
    return "-".join(f"{k}={v}" for k, v in case.items())


def _prepared(case):
    case = dict(case)
    horizon = case.pop("horizon", False)
    data = problem_dict(**case)
    if horizon:
        data["horizon"] = sum(p["duration"] for p in data["phases"])
        data["phases"][0]["duration_bounds"] = [0.1, 0.75]
    return prepared(data)


def _nominal(prep, w):
    """The kernels' rollout at w (zero gains), and their gradient of what the
    optimiser sees (J plus, under a horizon, the consistency term)."""
    lay = prep.layout
    kern = ddp.stagewise_for(lay)
    dur = ddp._Durations(lay, None)
    nc, n = lay.n_controls, lay.model.n
    U = np.ascontiguousarray(w[:nc].reshape(-1, lay.m))
    z = w[nc:].copy()
    T = dur.T(z)
    X = np.zeros((kern.nodes, n))
    kern.kff[:] = 0.0
    kern.Kfb[:] = 0.0
    inf = np.full(lay.m, np.inf)
    J = kern.rollout(U.copy(), X, 0.0, T, lay.p, -inf, inf, U, X) + dur.penalty(z)[0]
    gu = kern.data(U, X, T, lay.p)
    gz = dur.penalty(z)[1]
    if dur.nz:
        gT = kern.g_aug[:, n:].sum(axis=0) + kern.time_weight
        gz = gz + dur.jacobian(z, gT).T @ gT
    return kern, dur, U, X, z, J, np.concatenate([gu.reshape(-1), gz])


@pytest.mark.parametrize("case", CASES, ids=_id)
def test_stage_data_gradient_is_the_adjoint_gradient(case):
    prep = _prepared(case)
    w = random_w(prep, seed=3)
    kern, dur, U, X, z, J, g = _nominal(prep, w)
    # The rollout integrates with the sweep's arithmetic: the same J.
    assert J == pytest.approx(prep.layout.cost(w), rel=1e-14)
    # Against the adjoint sweep's gradient of the same cost (itself held to
    # the complex step of J in tests/backends), and the complex step of J
    # on the controls and durations.
    _, ref = prep.layout.fun(w)
    assert np.max(np.abs(g - ref)) <= 1e-10 * np.max(np.abs(ref))
    if prep.layout.horizon is None:
        cs = complex_step_gradient(prep, w)
        assert np.max(np.abs(g - cs)) <= 1e-10 * np.max(np.abs(cs))


@pytest.mark.parametrize("case", CASES, ids=_id)
def test_riccati_step_is_the_newton_step(case):
    """δu (and δz) of the recursion, rolled through the linearised dynamics, is -H⁻¹g.

    Taken near the optimum (where H is positive definite, so δ = 0): the
    linear solve of a well-conditioned dense system agrees to ~1e-12; 1e-7
    relative allows for H's condition number (~1e4 here).  H is assembled
    from the numpy backend's complex-step H·p (with the consistency term's
    Gauss-Newton Hessian under a horizon, as the method uses).
    """
    prep = _prepared(case)
    lay = prep.layout
    opt = solve(prep, method="lbfgs", continuation=[])
    w = opt.w + 0.02 * np.random.default_rng(1).standard_normal(lay.size)
    kern, dur, U, X, z, _, g = _nominal(prep, w)
    inf = np.full(lay.m, np.inf)
    ok, d1, d2 = kern.riccati(U, 0.0, -inf, inf)
    assert ok
    n = lay.model.n
    JT = dur.jacobian(z, kern.g_aug[:, n:].sum(axis=0) + kern.time_weight) if dur.nz else None
    dz, e1, e2 = (dur.step(kern, z, JT, dur.penalty(z)[1], n) if dur.nz
                  else (np.zeros(0), 0, 0))
    xi = np.zeros(kern.A.shape[1])
    if dur.nz:
        xi[n:] = JT @ dz
    du = np.zeros_like(U)
    for k in range(len(U)):
        du[k] = kern.kff[k] + kern.Kfb[k] @ xi
        xi = kern.A[k] @ xi + kern.B[k] @ du[k]
    H = np.array([lay.hessp(w, e) for e in np.eye(lay.size)])
    newton = -np.linalg.solve(0.5 * (H + H.T), g)
    step = np.concatenate([du.reshape(-1), dz])
    assert np.max(np.abs(step - newton)) <= 1e-7 * np.max(np.abs(newton))
    # The model's predicted change at α = 1 is its minimum, -½ gᵀH⁻¹g.
    assert d1 + d2 + e1 + e2 == pytest.approx(0.5 * g @ newton, rel=1e-7)


# Both paths of the real kernel (without and with durations as states), each
# on mixed dynamics forms; compiling the complex reference is the slow part.
REFERENCE_CASES = [CASES[2], CASES[4]]


@pytest.mark.parametrize("case", REFERENCE_CASES, ids=_id)
def test_real_stage_kernel_is_the_complex_step_kernel(case):
    """The stage data come from symbolic second derivatives in real
    arithmetic; the complex-step kernel (each column one complex step through
    an RK4 step and its adjoint, held to the adjoint sweep above) is the
    reference.  Both are exact, so they agree to round-off: 1e-12 relative
    (measured ~3e-16)."""
    prep = _prepared(case)
    w = random_w(prep, seed=5)
    kern, dur, U, X, z, J, g = _nominal(prep, w)
    T, p = dur.T(z), prep.layout.p
    real = [np.zeros_like(a) for a in (kern.A, kern.B, kern.H, kern.gu, kern.g_aug)]
    cplx = [np.zeros_like(a) for a in real]
    lam_real = kern.module.stage_data_real(X, U, p, T, kern.offs, *real)
    lam_cplx = reference_module(kern).stage_data(X, U, p, T, kern.offs, *cplx)
    for a, b in zip(real + [lam_real], cplx + [lam_cplx]):
        assert np.max(np.abs(a - b)) <= 1e-12 * max(np.max(np.abs(b)), 1e-300)
    # a Hessian, not zeros on both sides (and the duration rows where they are states)
    assert np.max(np.abs(real[2][:, :kern.A.shape[1]])) > 0
    if kern.n_dur:
        assert np.max(np.abs(real[2][:, prep.layout.model.n:kern.A.shape[1]])) > 0


def test_linear_quadratic_problem_in_one_newton_step():
    """J is quadratic in U: one exact Newton step lands on the optimum, so by
    default the method runs no penalty-continuation stages there; stages the
    file asks for are run (one step each, to the same optimum)."""
    from tests.optima.test_lq_optimum import _affine_rk4, _problem

    H, g, c = _affine_rk4()
    u_star = np.linalg.solve(H, -g)
    problem = _problem("ddp")
    prep = prepare(problem)
    assert prep.quadratic
    res = solve(prep)
    assert res.success, res.message
    assert res.nit == 1 and "continuation" not in res.message
    assert np.max(np.abs(res.w - u_star)) <= 1e-8 * np.max(np.abs(u_star))
    # its step search is the rollout, whatever the file's line search says
    assert (res.method, res.line_search) == ("ddp", "rollout")
    problem.solver.continuation = [1e-2]  # written in the file: honoured
    staged = solve(prep)
    assert staged.nit == 2 and "continuation over 0.01" in staged.message
    assert np.max(np.abs(staged.w - u_star)) <= 1e-8 * np.max(np.abs(u_star))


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


def test_narrowed_bracket_leaves_the_gains_of_the_delta_it_returns():
    """Three bisections in log δ of [1, 100] find the least positive definite
    δ (here 3.7) to a factor 100^(1/8), and the kernels end on that δ's gains."""

    class Kernels:
        calls = []

        def riccati(self, U, delta, lo, hi):
            self.calls.append(delta)
            return delta >= 3.7, -delta, delta / 2

    kern = Kernels()
    d1, d2, delta = ddp._narrow(kern, None, None, None, 1.0, 100.0, (-100.0, 50.0))
    assert 3.7 <= delta <= 3.7 * 100 ** (1 / 8)
    assert (d1, d2) == (-delta, delta / 2)
    assert kern.calls[-1] == delta


def test_duration_step_stops_at_the_projections_first_kink():
    """Along z + t dz the projection T = P(z) is affine up to the fraction
    that ``reach`` returns and bends right after it.  Reference: P itself,
    sampled (a midpoint off the chord is a kink inside the interval)."""
    lay = _prepared(CASES[4]).layout
    dur = ddp._Durations(lay, None)
    z = np.array([0.6, 0.9, 1.2])  # on the horizon 2.7, inside [0.1, 0.75] x ...
    dur.jacobian(z, np.zeros(len(lay.steps)))
    dz = np.array([0.8, -0.5, -0.3])  # the first duration crosses 0.75 at t = 0.15 / 0.8

    def bent(a, b):
        mid = dur.T(z + 0.5 * (a + b) * dz)
        return np.max(np.abs(mid - 0.5 * (dur.T(z + a * dz) + dur.T(z + b * dz)))) > 1e-12

    t = dur.reach(z, dz)
    assert t == pytest.approx(0.15 / 0.8, rel=1e-12)
    assert not bent(0.0, t)
    assert bent(t * (1 - 1e-3), t * 1.01)
    # a step that crosses no kink keeps its full length
    assert dur.reach(z, 0.01 * dz / t) == 1.0
