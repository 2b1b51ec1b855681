"""The optimum of a switched linear-quadratic problem, solved independently.

With u held on each step, one RK4 step of dx/dt = A x + B u is affine in
(x_k, u_k), and so is every stage state; the RK4 quadrature of the running
cost ½xᵀQx + ½uᵀRu is then quadratic in the stacked controls, and so is J
with linear point constraints.  The test builds J = ½ uᵀHu + gᵀu + c by
linear algebra of its own (no mpdopt code) and solves H u = -g; the
solver's optimum must agree to 1e-8 relative in u and J.

Tolerance: with gtol = 1e-11 the solver's u is within |H⁻¹| · 1e-11 · √N of
the optimum; H's smallest eigenvalue here is ≥ h · Qu ≈ 2e-3, so the error
is ≲ 1e-7 absolute on controls of order 1-10 only in the worst direction and
in practice ~1e-10; 1e-8 relative leaves margin above round-off.
"""

import numpy as np
import pytest

from mpdopt_cli import solve
from mpdopt_cli.spec import problem_from_dict

A1 = np.array([[0.0, 1.0], [0.0, 0.0]])
A2 = np.array([[0.0, 1.0], [-4.0, -0.5]])
B1 = np.array([[0.0], [1.0]])
B2 = np.array([[0.0], [2.0]])
QX, QU = np.diag([1.0, 0.5]), np.array([[0.1]])
X0 = np.array([1.0, 0.0])
# Point constraints: x(T1) - [0.3, 0] with Q = 100, x(T) with Q = 1e3.
PHASES = [dict(A=A1, B=B1, T=1.0, N=20, F=np.eye(2), r=np.array([0.3, 0.0]), Q=100.0),
          dict(A=A2, B=B2, T=0.8, N=16, F=np.eye(2), r=np.zeros(2), Q=1e3)]


def _affine_rk4():
    """x and J as affine/quadratic maps of the stacked controls."""
    n_u = sum(p["N"] for p in PHASES)
    # x = Mx @ u + cx  (affine in u)
    Mx, cx = np.zeros((2, n_u)), X0.copy()
    H, g, c = np.zeros((n_u, n_u)), np.zeros(n_u), 0.0
    col = 0

    def add_quadratic(M, v, Q, weight):
        nonlocal H, g, c
        H += weight * M.T @ Q @ M
        g += weight * M.T @ Q @ v
        c += 0.5 * weight * v @ Q @ v

    for p in PHASES:
        A, B, h = p["A"], p["B"], p["T"] / p["N"]
        for _ in range(p["N"]):
            E = np.zeros((1, n_u))
            E[0, col] = 1.0  # u_k as a map of the stacked u
            stages_M, stages_c = [Mx], [cx]
            K_M, K_c = [], []
            for s, a in enumerate((0.5, 0.5, 1.0, None)):
                KM = A @ stages_M[-1] + B @ E
                Kc = A @ stages_c[-1]
                K_M.append(KM)
                K_c.append(Kc)
                if a is not None:
                    stages_M.append(Mx + a * h * KM)
                    stages_c.append(cx + a * h * Kc)
            for wgt, SM, Sc in zip((1, 2, 2, 1), stages_M, stages_c):
                add_quadratic(SM, Sc, QX, h * wgt / 6)
                add_quadratic(E, np.zeros(1), QU, h * wgt / 6)
            Mx = Mx + h / 6 * (K_M[0] + 2 * K_M[1] + 2 * K_M[2] + K_M[3])
            cx = cx + h / 6 * (K_c[0] + 2 * K_c[1] + 2 * K_c[2] + K_c[3])
            col += 1
        add_quadratic(p["F"] @ Mx, p["F"] @ cx - p["r"], p["Q"] * np.eye(2), 1.0)
    return H, g, c


def _problem(method):
    phases = []
    for i, (p, dyn) in enumerate(zip(PHASES, [{"x": "v", "v": "u"},
                                               {"x": "v", "v": "-4*x - 0.5*v + 2*u"}])):
        phases.append({"duration": p["T"], "steps": p["N"], "dynamics": dyn,
                       "cost": {"Qx": [1.0, 0.5], "Qu": 0.1},
                       "point_constraint": {"f": [f"x - {p['r'][0]}", f"v - {p['r'][1]}"],
                                            "Q": p["Q"]}})
    return problem_from_dict({
        "name": "lq", "states": ["x", "v"], "controls": ["u"],
        "initial": {"x": 1.0, "v": 0.0}, "phases": phases,
        "solver": {"method": method, "max_iter": 5000, "tol": 0.0, "gtol": 1e-11,
                   "backend": "numpy"}})


@pytest.mark.parametrize("method", ["lbfgs"])
def test_solver_reaches_the_linear_algebra_optimum(method):
    H, g, c = _affine_rk4()
    u_star = np.linalg.solve(H, -g)
    J_star = 0.5 * u_star @ H @ u_star + g @ u_star + c
    res = solve(_problem(method))
    assert res.success, res.message
    u = res.w
    assert np.max(np.abs(u - u_star)) <= 1e-8 * np.max(np.abs(u_star))
    assert res.cost == pytest.approx(J_star, rel=1e-8)
    # The independent J agrees with the integrated one at the solver's u too.
    assert 0.5 * u @ H @ u + g @ u + c == pytest.approx(res.cost, rel=1e-12)
