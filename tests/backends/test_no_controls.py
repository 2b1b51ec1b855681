"""A pure switching-time problem (no controls) by every method on both backends.

The ``linsys`` test of SwitchTimeOpt.jl (Stellato, Ober-Blöbaum and Goulart,
"Second-order switching time optimization for switched dynamical systems",
IEEE TAC 2017): two autonomous linear modes

    x' = A1 x on [0, τ],   x' = A2 x on [τ, T],   x(0) = (1, 1),  T = 1,
    J(τ) = ∫_0^T xᵀx dt,

with A1 = [[-1, 0], [1, 2]], A2 = [[1, 1], [1, -2]], published τ* = 0.264866,
J* = 5.254543.  (The test's file sets t0 = 0 and tf = 1, the package's
defaults; with T = 2 the optimum is elsewhere, τ = 0.5287, J = 50.89.)
SwitchTimeOpt integrates linear modes exactly (matrix exponentials), so those
are the continuous optimum: :func:`continuous_cost` reproduces them with the
Van Loan block exponential, to the printed digits.

mpdopt minimises the RK4-discretised J instead (section 2 of the contract),
whose minimiser differs by O(h⁴).  :func:`discrete_cost` evaluates that
discrete J here in plain numpy, from the contract's equations and nothing of
mpdopt, so each solve is held to the discrete optimum of its own mesh to
round-off level (τ to 1e-7, J to 1e-10 relative), and the mesh error itself
is checked against the continuous optimum: with 10 steps per phase the RK4
error is 1.1e-5 in J and 5e-8 in τ (measured; ×1/16 per halving of h), so
the published numbers are matched to 2e-5 in J and 1e-6 in τ.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.optimize import minimize_scalar

from mpdopt_cli import solve
from mpdopt_cli.errors import ProblemError
from mpdopt_cli.spec import problem_from_dict

A1 = np.array([[-1.0, 0.0], [1.0, 2.0]])
A2 = np.array([[1.0, 1.0], [1.0, -2.0]])
X0 = np.array([1.0, 1.0])
T = 1.0
TAU_PUBLISHED, J_PUBLISHED = 0.264866, 5.254543
BOUNDS = (0.01, 0.99)
STEPS = 10


def continuous_cost(tau: float) -> float:
    """J(τ) exactly: x(h) = e^{Ah} x, ∫_0^h xᵀx = x_startᵀ W(h) x_start (Van Loan 1978)."""
    def flow(A, h):
        E = expm(np.block([[-A.T, np.eye(2)], [np.zeros((2, 2)), A]]) * h)
        return E[2:, 2:], E[2:, 2:].T @ E[:2, 2:]
    P1, W1 = flow(A1, tau)
    x1 = P1 @ X0
    _, W2 = flow(A2, T - tau)
    return float(X0 @ W1 @ X0 + x1 @ W2 @ x1)


def discrete_cost(tau: float, steps: int) -> float:
    """The RK4 J of the contract: steps of h = T_i / N, L = xᵀx at each stage."""
    x, J = X0.copy(), 0.0
    for A, duration in ((A1, tau), (A2, T - tau)):
        h = duration / steps
        for _ in range(steps):
            k1 = A @ x
            x2 = x + 0.5 * h * k1
            k2 = A @ x2
            x3 = x + 0.5 * h * k2
            k3 = A @ x3
            x4 = x + h * k3
            k4 = A @ x4
            J += h / 6.0 * (x @ x + 2.0 * x2 @ x2 + 2.0 * x3 @ x3 + x4 @ x4)
            x = x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return J


def _minimise(f) -> tuple[float, float]:
    res = minimize_scalar(f, bounds=BOUNDS, method="bounded", options={"xatol": 1e-12})
    return float(res.x), float(res.fun)


@pytest.fixture(scope="module")
def discrete_optimum():
    return _minimise(lambda tau: discrete_cost(tau, STEPS))


def test_published_values_are_the_continuous_optimum():
    tau, J = _minimise(continuous_cost)
    assert abs(tau - TAU_PUBLISHED) < 5e-7 and abs(J - J_PUBLISHED) < 5e-7
    # the discrete J converges to it as h⁴: 10 → 20 steps divides the error by ~16
    e10 = abs(_minimise(lambda t: discrete_cost(t, 10))[1] - J)
    e20 = abs(_minimise(lambda t: discrete_cost(t, 20))[1] - J)
    assert e10 < 2e-5 and 12 < e10 / e20 < 20


def _problem(method: str, backend: str):
    phase = {"steps": STEPS, "optimize_duration": True, "duration_bounds": list(BOUNDS),
             "cost": {"running": "x1**2 + x2**2"}}
    return problem_from_dict({
        "name": "switchtimeopt-linsys", "states": ["x1", "x2"], "controls": [],
        "initial": {"x1": 1.0, "x2": 1.0}, "horizon": T,
        "phases": [
            {**phase, "name": "mode1", "duration": 0.5,
             "dynamics": {"x1": "-x1", "x2": "x1 + 2*x2"}},
            {**phase, "name": "mode2", "duration": 0.5,
             "dynamics": {"x1": "x1 + x2", "x2": "x1 - 2*x2"}},
        ],
        # tol = 0: stop on the gradient alone (J'' ≈ 60, so τ is pinned to ~1e-9)
        "solver": {"method": method, "backend": backend, "tol": 0, "gtol": 1e-8,
                   "max_iter": 200},
    })


@pytest.mark.parametrize("backend", ["numba", "numpy"])
@pytest.mark.parametrize("method", ["auto", "lbfgs", "cg", "sd", "newton-cg"])
def test_switch_time_by_every_method(method, backend, discrete_optimum):
    tau_d, J_d = discrete_optimum
    res = solve(_problem(method, backend))
    assert res.success, res.message
    tau = res.durations[0]
    assert sum(res.durations) == pytest.approx(T, abs=1e-12)
    assert abs(tau - tau_d) < 1e-7, (tau, tau_d)
    assert res.cost == pytest.approx(J_d, rel=1e-10)
    assert res.cost == pytest.approx(discrete_cost(tau, STEPS), rel=1e-12)
    # and, within the mesh's RK4 error, the published optimum
    assert abs(tau - TAU_PUBLISHED) < 1e-6 and abs(res.cost - J_PUBLISHED) < 2e-5


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_ddp_needs_controls_and_auto_does_not_pick_it(backend):
    with pytest.raises(ProblemError, match="no controls") as info:
        solve(_problem("ddp", backend))
    assert info.value.path == "solver.method"
