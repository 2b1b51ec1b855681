"""Every method and line search against independent minimisers."""

import numpy as np
import pytest
from scipy.optimize import lsq_linear, rosen, rosen_der, rosen_hess_prod

from mpdopt_cli.optimize import LINE_SEARCHES, METHODS, minimize
from mpdopt_cli.optimize.descent import LineSearchMethod

# the methods of a plain cost function (ddp works on a problem's layout)
METHOD_NAMES = [k for k, cls in METHODS.items() if issubclass(cls, LineSearchMethod)]
SEARCH_NAMES = list(LINE_SEARCHES)


def quadratic(n=8, cond=30.0, seed=0):
    """0.5 x'Hx - b'x with a random rotation and eigenvalues in [1, cond]."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    h = (q * np.logspace(0, np.log10(cond), n)) @ q.T
    h = 0.5 * (h + h.T)
    b = rng.standard_normal(n)

    def fun(x):
        return 0.5 * x @ h @ x - b @ x, h @ x - b

    return fun, h, b


@pytest.mark.parametrize("line_search", SEARCH_NAMES)
@pytest.mark.parametrize("method", METHOD_NAMES)
def test_convex_quadratic_minimiser(method, line_search):
    fun, h, b = quadratic()
    x_star = np.linalg.solve(h, b)
    res = minimize(fun, np.zeros(8), method=method, line_search=line_search, tol=0.0,
                   gtol=1e-10, max_iter=5000, hessp=lambda x, p: h @ p)
    assert res.success, res.message
    # The stop is on the gradient (1e-10) or at round-off of the cost: at
    # |f| ~ 1, f - f* ~ 1e-15 bounds |x - x*| by sqrt(2e-15 / lambda_min)
    # ~ 5e-8, and |g| < 1e-10 bounds it by 1e-10; 1e-6 relative leaves margin.
    err = np.max(np.abs(res.x - x_star)) / np.max(np.abs(x_star))
    assert err < 1e-6, (method, line_search, err, res.message)
    assert res.method == method and res.line_search == line_search


@pytest.mark.parametrize("n", [2, 10])
@pytest.mark.parametrize("method", ["lbfgs", "cg"])
def test_rosenbrock(method, n):
    x0 = np.full(n, -1.2)
    x0[1::2] = 1.0
    res = minimize(lambda x: (rosen(x), rosen_der(x)), x0, method=method, tol=0.0,
                   gtol=1e-9, max_iter=5000)
    assert res.success, res.message
    # The minimiser is (1, ..., 1); at gtol 1e-9 the error is ~1e-9 / lambda_min
    # of the Hessian there (~4e-3 for n = 10): ~3e-7 < 1e-6.
    np.testing.assert_allclose(res.x, np.ones(n), rtol=0, atol=1e-6)


def test_newton_cg_rosenbrock():
    x0 = np.array([-1.2, 1.0, -1.2, 1.0, -1.2])
    res = minimize(lambda x: (rosen(x), rosen_der(x)), x0, method="newton-cg",
                   hessp=rosen_hess_prod, tol=0.0, gtol=1e-10)
    assert res.success, res.message
    np.testing.assert_allclose(res.x, np.ones(5), atol=1e-7)
    assert res.nhev > 0
    # Near the minimiser the forcing term eta = sqrt(|g|) gives convergence
    # of order 1.5 (Nocedal & Wright, Thm. 7.2): |g_{k+1}| <= C |g_k|^1.5.
    norms = []
    minimize(lambda x: (rosen(x), rosen_der(x)), np.full(5, 1.02), method="newton-cg",
             hessp=rosen_hess_prod, tol=0.0, gtol=1e-12,
             callback=lambda r: norms.append(r.gradient_norm))
    assert len(norms) <= 10
    tail = [g for g in norms if 1e-12 < g < 1e-2]
    assert len(tail) >= 2
    assert all(b < 100 * a ** 1.5 for a, b in zip(tail, tail[1:]))


def test_newton_cg_needs_hessp():
    fun, _, _ = quadratic()
    with pytest.raises(ValueError, match="Hessian-vector products"):
        minimize(fun, np.zeros(8), method="newton-cg")


def bounded_problem():
    """0.5|Ax - c|^2 in a box that cuts off the unconstrained minimiser."""
    rng = np.random.default_rng(3)
    a = rng.standard_normal((12, 6))
    c = 3.0 * rng.standard_normal(12)
    lb = np.array([-0.5, -np.inf, 0.0, -1.0, -0.2, -np.inf])
    ub = np.array([0.5, 0.3, np.inf, 1.0, 0.2, np.inf])

    def fun(x):
        r = a @ x - c
        return 0.5 * r @ r, a.T @ r

    ref = lsq_linear(a, c, bounds=(lb, ub), tol=1e-14, lsmr_tol="auto", method="bvls")
    return fun, a, lb, ub, ref.x


@pytest.mark.parametrize("line_search", SEARCH_NAMES)
@pytest.mark.parametrize("method", ["sd", "cg", "lbfgs", "newton-cg"])
def test_bounded_quadratic(method, line_search):
    fun, a, lb, ub, x_ref = bounded_problem()
    free_ref = (x_ref > lb + 1e-9) & (x_ref < ub - 1e-9)
    assert 0 < free_ref.sum() < 6      # some bounds active, some not: a real test
    iterates = []
    res = minimize(fun, np.full(6, 2.0), method=method, line_search=line_search,
                   bounds=(lb, ub), tol=0.0, gtol=1e-9, max_iter=5000,
                   hessp=lambda x, p: a.T @ (a @ p),
                   callback=lambda r: iterates.append(r.x))
    assert res.success, res.message
    for x in iterates + [res.x]:
        assert np.all(x >= lb) and np.all(x <= ub)
    # bvls solves the box least-squares problem exactly (active-set method).
    # Ours stops at |projected g| < 1e-9 or, for sd, where the cost (~10)
    # stops changing in floating point, |projected g| ~ 1e-7; A'A's smallest
    # eigenvalue (~1) turns either into < 1e-6 on x.
    np.testing.assert_allclose(res.x, x_ref, atol=1e-6)
    assert res.gradient_norm < 1e-6


def test_x0_outside_box_is_projected():
    fun, _, lb, ub, x_ref = bounded_problem()
    seen = []

    def counted(x):
        seen.append(x.copy())
        return fun(x)

    res = minimize(counted, np.full(6, 50.0), bounds=(lb, ub), gtol=1e-9, tol=0.0)
    assert np.all(seen[0] <= ub) and np.all(seen[0] >= lb)
    np.testing.assert_allclose(res.x, x_ref, atol=1e-6)


@pytest.mark.parametrize("line_search", SEARCH_NAMES)
@pytest.mark.parametrize("method", ["sd", "cg", "lbfgs"])
def test_infinite_beyond_radius(method, line_search):
    # A shifted quadratic that is +inf (or NaN) outside |x| < 2; the trial
    # step 100 overshoots that radius at once.
    centre = np.array([1.0, -0.5, 0.8])
    weights = np.array([1.0, 5.0, 20.0])

    def fun(x):
        if x @ x >= 4.0:
            return (np.nan if x[0] > 0 else np.inf), np.full(3, np.nan)
        return 0.5 * np.sum(weights * (x - centre) ** 2), weights * (x - centre)

    res = minimize(fun, np.zeros(3), method=method, line_search=line_search, tol=0.0,
                   gtol=1e-9, max_iter=5000, options={"initial_step": 100.0})
    assert res.success, res.message
    np.testing.assert_allclose(res.x, centre, atol=1e-7)
    assert all(np.isfinite(res.cost_history))


@pytest.mark.parametrize("line_search", SEARCH_NAMES)
@pytest.mark.parametrize("method", METHOD_NAMES)
def test_history_is_consistent(method, line_search):
    fun, h, _ = quadratic(seed=1)
    res = minimize(fun, np.ones(8), method=method, line_search=line_search,
                   max_iter=40, hessp=lambda x, p: h @ p)
    assert len(res.cost_history) == res.nit + 1
    assert len(res.step_history) == res.nit
    assert np.all(np.diff(res.cost_history) <= 0)
    assert res.cost_history[-1] == res.fun
    f, g = fun(res.x)
    assert f == res.fun
    np.testing.assert_array_equal(g, res.jac)


def test_fun_only_is_used_and_counted():
    fun, _, _ = quadratic()
    calls = {"fun": 0, "value": 0}

    def counted(x):
        calls["fun"] += 1
        return fun(x)

    def value(x):
        calls["value"] += 1
        return fun(x)[0]

    res = minimize(counted, np.zeros(8), method="cg", line_search="brent", fun_only=value)
    assert calls["value"] > 0
    assert res.nfev == calls["fun"] + calls["value"]
    assert res.njev == calls["fun"]


def test_shaped_variable():
    # x may have any shape: gradients and results keep it.
    target = np.arange(6.0).reshape(2, 3)
    res = minimize(lambda x: (np.sum((x - target) ** 2), 2 * (x - target)),
                   np.zeros((2, 3)), gtol=1e-10)
    assert res.x.shape == (2, 3) and res.jac.shape == (2, 3)
    np.testing.assert_allclose(res.x, target, atol=1e-9)
