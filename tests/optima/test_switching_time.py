"""An optimised switch time against its closed form.

The autonomous switched linear system (no controls at all)

    x' = A1 x on [0, τ],   x' = A2 x on [τ, T],   x(0) = x0,  T = 2 fixed,
    J(τ) = ∫ ½ xᵀQx dt + ½ x(T)ᵀ QT x(T),

is solved by mpdopt with both phases `optimize_duration` and `horizon = T`,
so the switch time τ is the only decision variable.  The reference is
computed here without any mpdopt code: the flow of each phase is
expm(A h), its running cost ½ x_startᵀ W(h) x_start with the Van Loan block
exponential W(h) = ∫_0^h e^{Aᵀs} Q e^{As} ds, J(τ) minimised with
scipy.optimize.minimize_scalar and polished on the closed-form derivative
dJ/dτ = x(τ)ᵀ S (A1 - A2) x(τ), S the cost-to-go matrix of phase 2
(dS/ds = Q + A2ᵀS + SA2, so the running-cost terms cancel).

Tolerances.  The solver minimises the RK4-discretised J, which differs from
the continuous one by O(h⁴); its minimiser moves by O(h⁴) too.  The test
solves with 100 and 200 steps per phase and asserts that the two switch
times agree to 1e-7 (measured 1.8e-9): with the h⁴ law the 200-step τ is
then within (1e-7)/15 < 1e-8 of the continuous τ*, well below the 1e-6 the
comparison allows (measured 1.1e-10).  The cost is checked the same way:
|J_200 - J(τ*)| < 1e-7 (measured 1.3e-8 on J ≈ 84.9), and the Richardson
extrapolation (16 J_200 - J_100)/15 must hit J(τ*) to 1e-9 (measured
1.5e-10), which only holds when the discretisation error really is the RK4
h⁴ term and not a wrong gradient or a wrong switch.
"""

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.optimize import brentq, minimize_scalar

from mpdopt_cli import solve
from mpdopt_cli.spec import problem_from_dict

A1 = np.array([[-1.0, 0.0], [1.0, 2.0]])   # mode 1: one unstable direction
A2 = np.array([[1.0, 1.0], [1.0, -2.0]])   # mode 2: a saddle
Q = np.eye(2)                               # running weight ½ xᵀQx
QT = np.eye(2)                              # terminal weight ½ x(T)ᵀQT x(T)
X0 = np.array([1.0, 1.0])
T = 2.0
BOUNDS = (0.01, 1.99)


def _flow_and_gramian(A, h):
    """(e^{Ah}, ∫_0^h e^{Aᵀs} Q e^{As} ds) by one block exponential (Van Loan 1978)."""
    n = A.shape[0]
    E = expm(np.block([[-A.T, Q], [np.zeros((n, n)), A]]) * h)
    Phi = E[n:, n:]
    return Phi, Phi.T @ E[:n, n:]


def _cost_to_go(h):
    """S with ½ xᵀSx the cost of running mode 2 for h seconds from x, end cost included."""
    Phi2, W2 = _flow_and_gramian(A2, h)
    return W2 + Phi2.T @ QT @ Phi2


def continuous_cost(tau):
    Phi1, W1 = _flow_and_gramian(A1, tau)
    x1 = Phi1 @ X0
    return 0.5 * X0 @ W1 @ X0 + 0.5 * x1 @ _cost_to_go(T - tau) @ x1


def continuous_slope(tau):
    """dJ/dτ = x(τ)ᵀ S(T - τ) (A1 - A2) x(τ)."""
    x1 = expm(A1 * tau) @ X0
    return float(x1 @ _cost_to_go(T - tau) @ (A1 - A2) @ x1)


@pytest.fixture(scope="module")
def tau_star():
    res = minimize_scalar(continuous_cost, bounds=BOUNDS, method="bounded",
                          options={"xatol": 1e-12})
    assert BOUNDS[0] + 0.1 < res.x < BOUNDS[1] - 0.1, "the reference optimum must be interior"
    # minimize_scalar works on values only, so it is limited to ~sqrt(eps)·τ ≈ 1e-8;
    # the root of the closed-form slope is exact to round-off.
    root = brentq(continuous_slope, res.x - 1e-3, res.x + 1e-3, xtol=1e-15)
    assert abs(root - res.x) < 1e-7
    return root


def test_reference_slope_is_the_derivative_of_the_reference_cost():
    # Guards the reference itself: central differences, error O(δ²) ≈ 1e-10 · J'''.
    for tau in (0.3, 0.6, 1.2):
        d = 1e-5
        fd = (continuous_cost(tau + d) - continuous_cost(tau - d)) / (2 * d)
        assert continuous_slope(tau) == pytest.approx(fd, rel=1e-7)


def _matrix_rhs(A):
    return {f"x{i + 1}": " + ".join(f"({float(A[i, j])!r})*x{j + 1}" for j in range(2))
            for i in range(2)}


def _problem(steps, tau0=1.0):
    phase = {"steps": steps, "optimize_duration": True, "duration_bounds": list(BOUNDS),
             "cost": {"Qx": Q.tolist()}}
    return problem_from_dict({
        "name": "switch-time",
        "states": ["x1", "x2"],
        "controls": [],
        "initial": {"x1": X0[0], "x2": X0[1]},
        "horizon": T,
        "phases": [
            {**phase, "name": "mode1", "duration": tau0, "dynamics": _matrix_rhs(A1)},
            {**phase, "name": "mode2", "duration": T - tau0, "dynamics": _matrix_rhs(A2),
             "point_constraint": {"f": ["x1", "x2"], "Q": QT.tolist()}},
        ],
        # tol = 0: stop on the gradient only; J'' ≈ 80 here, so gtol = 1e-11 pins τ to ~1e-13.
        "solver": {"method": "lbfgs", "tol": 0, "gtol": 1e-11, "max_iter": 200,
                   "backend": "numpy"},
    })


@pytest.fixture(scope="module")
def solved():
    return {steps: solve(_problem(steps)) for steps in (100, 200)}


def test_switch_time_matches_the_matrix_exponential_optimum(solved, tau_star):
    coarse, fine = solved[100], solved[200]
    for res in (coarse, fine):
        assert res.success, res.message
    # The discretisation shift of τ is O(h⁴): halving h must change τ by far less than 1e-6.
    shift = abs(coarse.durations[0] - fine.durations[0])
    assert shift < 1e-7, f"τ moved by {shift:.3g} between 100 and 200 steps per phase"
    tau = fine.durations[0]
    assert abs(tau - tau_star) < 1e-6, f"τ = {tau!r}, closed form {tau_star!r}"


def test_durations_and_node_times_honour_the_horizon(solved, tau_star):
    res = solved[200]
    assert sum(res.durations) == pytest.approx(T, abs=1e-12)
    p1, p2 = res.phases
    assert p1.t_start == 0.0
    assert p1.t_end == pytest.approx(res.durations[0], abs=1e-12)
    assert p2.t_start == pytest.approx(p1.t_end, abs=1e-12)
    assert p2.t_end == pytest.approx(T, abs=1e-12)
    assert res.t[-1] == pytest.approx(T, abs=1e-12)
    assert np.all(np.diff(res.t) >= 0)
    # The state at the switch is the exact flow of mode 1 (RK4 error ~ h⁴·|A|⁵·|x| ≈ 1e-9).
    switch_row = np.flatnonzero(res.phase_index == 0)[-1]
    np.testing.assert_allclose(res.x[switch_row], expm(A1 * res.durations[0]) @ X0,
                               rtol=1e-7, atol=1e-7)


def test_cost_matches_the_continuous_cost_up_to_rk4_error(solved, tau_star):
    J_ref = continuous_cost(tau_star)
    J100, J200 = solved[100].cost, solved[200].cost
    assert abs(J200 - J_ref) < 1e-7, f"J = {J200!r}, continuous {J_ref!r}"
    richardson = (16 * J200 - J100) / 15
    assert abs(richardson - J_ref) < 1e-9, (
        f"(16 J_200 - J_100)/15 = {richardson!r} vs {J_ref!r}: the error is not O(h⁴)")


def test_switch_time_found_from_a_start_on_the_bound(tau_star):
    # J(0.01) ≈ 191.6 against J(τ*) ≈ 84.9 and dJ/dτ < 0 there: a descent method must leave.
    res = solve(_problem(50, tau0=BOUNDS[0]))
    assert abs(res.durations[0] - tau_star) < 1e-4, res.message
