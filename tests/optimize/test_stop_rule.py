"""Success means first-order stationary, at the scale the message states.

References: the exact minimiser of each quadratic (``numpy.linalg.solve``);
the paper's decrease test stays available as ``stop = "decrease"``.
"""

import re
from pathlib import Path

import numpy as np
import pytest

from mpdopt_cli.errors import ProblemError
from mpdopt_cli.optimize import StopRule, minimize


def quadratic(n, cond, scale=1.0, offset=0.0, seed=0):
    """offset + scale (½ xᵀHx - bᵀx), H of condition number ``cond``."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    h = q @ np.diag(np.logspace(0, np.log10(cond), n)) @ q.T
    b = h @ rng.standard_normal(n)

    def fun(x):
        return offset + scale * (0.5 * x @ h @ x - b @ x), scale * (h @ x - b)
    return fun, np.linalg.solve(h, b)


def _error(x, xs):
    return np.max(np.abs(x - xs)) / np.max(np.abs(xs))


@pytest.mark.parametrize("method", ["lbfgs", "cg"])
def test_badly_scaled_quadratic_stops_only_when_stationary(method):
    # J ~ 1e-4: every step lowers it by less than the default tol = 1e-10 long
    # before the minimum (the absolute decrease test stopped at ~1e-3 error).
    fun, xs = quadratic(20, 1e4, scale=1e-4)
    res = minimize(fun, np.zeros(20), method=method, max_iter=5000)
    assert res.success, res.message
    assert res.gradient_norm < 1e-8
    assert _error(res.x, xs) < 1e-5


@pytest.mark.parametrize("method", ["lbfgs", "cg"])
def test_a_rise_in_j_is_not_convergence(method):
    # A large offset: approximate Wolfe steps may raise J by its round-off,
    # which the absolute test J_k - J_{k+1} < tol took for convergence.
    fun, xs = quadratic(20, 1e10, offset=1e6)
    for stop in ("stationary", "decrease"):
        res = minimize(fun, np.zeros(20), method=method, max_iter=20000, stop=stop)
        last = res.cost_history[-2] - res.cost_history[-1]
        m = re.match(r"converged: cost decrease (\S+)", res.message)
        assert m is None or (float(m.group(1)) >= 0 and last >= 0), res.message
        if stop == "stationary" and res.success:
            g0 = np.max(np.abs(fun(np.zeros(20))[1]))
            assert (res.gradient_norm < 1e-8 * max(1.0, g0)
                    or res.message.startswith("converged: no further decrease")), res.message


def test_scaled_gradient_test_states_its_scale():
    fun, xs = quadratic(8, 1e2, scale=1e3)
    g0 = np.max(np.abs(fun(np.zeros(8))[1]))
    res = minimize(fun, np.zeros(8))
    m = re.fullmatch(r"converged: projected gradient inf-norm (\S+) < gtol 1e-8 x (\S+), "
                     r"its value at the start \(J (\S+), at the start (\S+)\)", res.message)
    assert m, res.message
    assert float(m.group(2)) == pytest.approx(g0, rel=0.05)
    assert float(m.group(3)) == pytest.approx(res.fun, rel=0.05, abs=1e-12)
    assert res.gradient_norm < 1e-8 * g0
    assert _error(res.x, xs) < 1e-8


def test_decrease_test_is_kept_as_an_option():
    fun, _ = quadratic(8, 1e2)
    res = minimize(fun, np.zeros(8), gtol=0.0, tol=1e-6, stop="decrease")
    assert res.message.startswith("converged: cost decrease")
    res = minimize(fun, np.zeros(8), gtol=0.0, tol=1e-6)  # not a stop test by default
    assert not res.message.startswith("converged: cost decrease")


def test_stop_rule_never_converges_on_a_rise():
    for stop in ("stationary", "decrease"):
        rule = StopRule(stop, tol=1e-10, gtol=1e-8, f0=1.0, gnorm0=0.4)
        assert rule.decrease(-2e-12) is None
        assert rule.gradient(0.4, 1.0) is None
    assert StopRule("decrease", 1e-10, 1e-8, 1.0, 0.4).decrease(5e-11)[0] == "tol"
    assert StopRule("stationary", 1e-10, 1e-8, 1.0, 0.4).decrease(5e-11) is None


def test_unknown_stop_is_a_problem_error():
    fun, _ = quadratic(4, 10.0)
    with pytest.raises(ProblemError, match="unknown stop 'sometimes'"):
        minimize(fun, np.zeros(4), stop="sometimes")


def test_runs_of_one_solve_share_the_least_start_scale():
    from mpdopt_cli.optimize.base import one_scale

    fun, xs = quadratic(8, 1e2)
    g0 = np.max(np.abs(fun(np.zeros(8))[1]))
    far = 100.0 * xs  # a later run's start, its gradient far above the first's
    g_far = np.max(np.abs(fun(far)[1]))
    assert g_far > 10 * g0
    alone = minimize(fun, far, method="sd", max_iter=100000)
    assert 1e-8 * g0 < alone.gradient_norm < 1e-8 * g_far  # its own, looser, scale
    with one_scale():
        first = minimize(fun, np.zeros(8), method="sd", max_iter=100000)
        second = minimize(fun, far, method="sd", max_iter=100000)
    for res in (first, second):
        assert res.success, res.message
        assert res.gradient_norm < 1e-8 * g0
        m = re.search(r"gtol 1e-8 x (\S+),", res.message)
        assert m and float(m.group(1)) == pytest.approx(g0, rel=0.05), res.message
    assert _error(second.x, xs) < _error(alone.x, xs)
    # outside, each run has its own scale again
    assert minimize(fun, far, method="sd", max_iter=100000).gradient_norm == alone.gradient_norm


def _lq(steps=20):
    from mpdopt_cli.spec.load import problem_from_dict, read_file

    path = Path(__file__).resolve().parents[2] / "problems" / "lq-double-integrator.toml"
    data = read_file(path)
    data["phases"][0]["steps"] = steps
    data["solver"].update(backend="numpy", continuation=[1e-4, 1e-2], method="lbfgs",
                          gtol=1e-8)
    return problem_from_dict(data, file=path)


def test_penalty_continuation_stops_at_the_first_stage_scale():
    # The final stage starts where the weaker stage ended, its gradient (the
    # raised penalty's) far above the first stage's start: stopped at its
    # own scale, it ended short of where the first stage's test stops.
    from mpdopt_cli import prepare, solve

    prep = prepare(_lq())
    layout = prep.layout
    w0 = layout.initial()
    starts = []
    for factor in (1e-4, 1e-2, 1.0):
        layout.set_penalty_scale(factor)
        starts.append(np.max(np.abs(layout.fun(w0)[1])))
    layout.set_penalty_scale(1.0)
    res = solve(prep)
    assert res.success, res.message
    assert res.gradient_norm < 1e-8 * max(1.0, starts[0]), res.message
    assert f"x {starts[0]:.2g}," in res.message or starts[0] <= 1.0
    # J is quadratic: the exact minimiser is one Newton step (ddp) from any start
    exact = solve(prep, method="ddp", continuation=[])
    assert res.cost == pytest.approx(exact.cost, rel=1e-13)
