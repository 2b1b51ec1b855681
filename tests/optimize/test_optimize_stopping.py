"""Stop tests, messages, callbacks, interrupts and argument errors."""

import re

import numpy as np
import pytest
from scipy.optimize import minimize as scipy_minimize

from mpdopt_cli.errors import ProblemError
from mpdopt_cli.optimize import minimize


def quadratic(n=6, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((n, n))
    h = a @ a.T + n * np.eye(n)
    b = rng.standard_normal(n)
    return (lambda x: (0.5 * x @ h @ x - b @ x, h @ x - b)), h, b


def test_tol_message():
    fun, _, _ = quadratic()
    res = minimize(fun, np.zeros(6), gtol=0.0, tol=1e-10, stop="decrease")
    assert res.success and res.status == 0
    m = re.fullmatch(r"converged: cost decrease (\S+) < tol 1e-10", res.message)
    assert m, res.message
    decrease = res.cost_history[-2] - res.cost_history[-1]
    assert decrease < 1e-10
    assert float(m.group(1)) == pytest.approx(decrease, rel=0.05, abs=1e-300)


def test_gtol_message_and_value():
    fun, _, _ = quadratic()
    res = minimize(fun, np.zeros(6), gtol=1e-3, tol=0.0, stop="decrease")  # absolute gtol
    assert res.success and res.status == 0
    assert re.fullmatch(r"converged: projected gradient inf-norm \S+ < gtol 0.001", res.message)
    assert res.gradient_norm == np.max(np.abs(fun(res.x)[1])) < 1e-3


def test_gtol_at_x0():
    fun, h, b = quadratic()
    res = minimize(fun, np.linalg.solve(h, b), gtol=1e-8)
    assert res.success and res.nit == 0 and res.cost_history == [res.fun]


def test_zero_gradient_stops_with_gtol_zero():
    res = minimize(lambda x: (float(x @ x), 2 * x), np.zeros(3), gtol=0.0, tol=0.0)
    assert res.success and res.nit == 0
    assert res.message == "converged: the projected gradient is exactly zero"


def test_max_iter_message():
    fun, _, _ = quadratic()
    res = minimize(fun, np.zeros(6), method="sd", max_iter=3, tol=0.0, gtol=0.0)
    assert not res.success and res.status == 1 and res.nit == 3
    assert res.message == ("not converged in 3 iterations; raise `solver.max_iter` "
                           "or loosen `solver.gtol`")


def test_roundoff_is_convergence():
    # With tol = gtol = 0 only the machine-precision test can stop the run.
    fun, h, b = quadratic()
    res = minimize(fun, np.zeros(6), tol=0.0, gtol=0.0, max_iter=10_000)
    assert res.success and res.status == 0, res.message
    assert res.message.startswith("converged: no further decrease at machine precision")
    np.testing.assert_allclose(res.x, np.linalg.solve(h, b), rtol=1e-7)


def test_wrong_gradient_fails_the_line_search():
    # The gradient's sign is flipped: -g is an ascent direction.
    fun, _, _ = quadratic()

    def wrong(x):
        f, g = fun(x)
        return f, -g

    res = minimize(wrong, np.ones(6))
    assert not res.success and res.status == 2
    assert res.message.startswith("line search failed at iteration 0")
    assert res.nit == 0 and len(res.cost_history) == 1


def test_non_finite_start():
    res = minimize(lambda x: (np.inf, x), np.ones(3))
    assert not res.success and res.status == 2
    assert "initial guess" in res.message


def test_callback_stop_iteration():
    fun, _, _ = quadratic()
    seen = []

    def callback(r):
        seen.append(r)
        assert set(r) >= {"x", "fun", "jac", "nit", "step", "gradient_norm"}
        if r.nit == 3:
            raise StopIteration

    res = minimize(fun, np.zeros(6), method="cg", callback=callback)
    assert res.status == 3 and not res.success and res.message == "stopped by callback"
    assert res.nit == 3 and len(seen) == 3
    np.testing.assert_array_equal(res.x, seen[-1].x)
    assert res.fun == seen[-1].fun == res.cost_history[-1]


def test_keyboard_interrupt_returns_best_iterate():
    fun, _, _ = quadratic()
    calls = [0]

    def interrupted(x):
        calls[0] += 1
        if calls[0] == 5:
            raise KeyboardInterrupt
        return fun(x)

    res = minimize(interrupted, np.zeros(6), method="sd", line_search="armijo")
    assert res.status == 3 and not res.success and res.message == "interrupted"
    # Four calls succeeded: the result is the last accepted iterate, whose
    # cost is the lowest of the history.
    assert res.nit >= 1
    assert res.fun == fun(res.x)[0] == min(res.cost_history)
    assert len(res.cost_history) == res.nit + 1


@pytest.mark.parametrize("kwargs, match", [
    ({"method": "bfgs"}, r"unknown method 'bfgs'; valid: \"ddp\", \"lbfgs\", \"cg\", "
                          r"\"sd\", \"newton-cg\""),
    ({"line_search": "exact"}, r"unknown line search 'exact'; valid: \"wolfe\", \"armijo\", "
                               r"\"brent\""),
    ({"options": {"c3": 1}}, r"unknown optimiser option 'c3'; valid: .*initial_step"),
    ({"max_iter": -1}, r"`solver.max_iter` must be a non-negative integer"),
    ({"max_iter": 2.5}, r"`solver.max_iter` must be a non-negative integer"),
    ({"tol": float("nan")}, r"`solver.tol` must be a non-negative number"),
    ({"gtol": -1.0}, r"`solver.gtol` must be a non-negative number"),
    ({"memory": 0}, r"`solver.memory` must be a positive integer"),
])
def test_argument_errors(kwargs, match):
    fun, _, _ = quadratic()
    with pytest.raises(ProblemError, match=match) as info:
        minimize(fun, np.zeros(6), **kwargs)
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize("bounds, match", [
    ((np.zeros(6), -np.ones(6)), "lower bound 0 > upper bound -1 at index 0"),
    ((np.zeros(5), np.ones(5)), "could not be broadcast|expected"),
])
def test_bound_errors(bounds, match):
    fun, _, _ = quadratic()
    with pytest.raises(ValueError, match=match):
        minimize(fun, np.zeros(6), bounds=bounds)


def log_spaced_quadratic(n, cond_exp, seed, scale=1.0):
    """Diagonal H with eigenvalues log-spaced in [1, 10**cond_exp].

    L-BFGS is invariant under rotations of the variables (its initial matrix
    is a multiple of the identity), so a diagonal H is as hard as a rotated one.
    """
    rng = np.random.default_rng(seed)
    ev = np.logspace(0, cond_exp, n)
    x_star = scale * rng.standard_normal(n)
    b = ev * x_star
    f_star = -0.5 * b @ x_star
    return (lambda x: (0.5 * x @ (ev * x) - b @ x, ev * x - b)), f_star


def iterations_to(history, f_star, rel):
    err = (np.asarray(history) - f_star) / abs(f_star)
    hits = np.flatnonzero(err < rel)
    return int(hits[0]) if hits.size else None


def test_lbfgs_ill_conditioned_1e8():
    # 30 variables, condition number 1e8, memory 30, from 0 (so f0 - f* = |f*|).
    fun, f_star = log_spaced_quadratic(30, 8, seed=0)
    res = minimize(fun, np.zeros(30), memory=30, tol=0.0, gtol=0.0, max_iter=1500)
    ours = iterations_to(res.cost_history, f_star, 1e-8)
    # Stated budget: 1e-8 relative cost error within 1200 iterations.  The
    # independent reference, scipy's L-BFGS-B with the same memory, needs
    # about 1070 on this problem (ours about the same, across seeds within
    # a few per cent either way); ours must not be more than 25 % slower.
    history = [fun(np.zeros(30))[0]]
    scipy_minimize(fun, np.zeros(30), jac=True, method="L-BFGS-B",
                   options={"maxcor": 30, "maxiter": 1500, "ftol": 0.0, "gtol": 0.0},
                   callback=lambda xk: history.append(fun(xk)[0]))
    ref = iterations_to(history, f_star, 1e-8)
    assert ours is not None and ours <= 1200, ours
    assert ours <= 1.25 * ref, (ours, ref)


def test_lbfgs_steady_progress_at_1e10():
    # 200 variables, eigenvalues 1 ... 1e10, f(x0) ~ 1e9: every iteration
    # lowers the cost, the gap shrinks 1e4-fold within 300 iterations, and
    # unit steps are accepted (about one evaluation per iteration).
    fun, f_star = log_spaced_quadratic(200, 10, seed=2, scale=0.1)
    x0 = np.full(200, 0.15)
    f0 = fun(x0)[0]
    assert 3e8 < f0 < 3e9
    res = minimize(fun, x0, max_iter=300, tol=0.0, gtol=0.0)
    gap = (np.asarray(res.cost_history) - f_star) / (f0 - f_star)
    assert res.nit == 300
    assert np.all(np.diff(res.cost_history) < 0)
    assert gap[-1] < 1e-4
    assert res.nfev < 1.3 * res.nit
