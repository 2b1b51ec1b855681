"""An independent build of section 2's discrete problem for a linear double integrator.

x = [position, velocity], dx/dt = F x + G u with u held constant on each of N
RK4 steps of h = T/N.  RK4 on a linear system is a linear map: each stage
state is a matrix times [x_k; u_k], so the node states are linear in U and
the running cost ½ xᵀQx x + ½ Qu u², integrated by the same RK4 stages, is
a quadratic form in U.  Everything here is numpy linear algebra, without
mpdopt's sweeps or adjoints.
"""

from __future__ import annotations

import numpy as np

F = np.array([[0.0, 1.0], [0.0, 0.0]])
G = np.array([[0.0], [1.0]])


def rk4_stage_maps(h: float):
    """(A, B, stages): x_{k+1} = A x_k + B u_k and the 4 stage-state maps on [x; u]."""
    n = 2
    E_x = np.hstack([np.eye(n), np.zeros((n, 1))])      # [x; u] -> x
    E_u = np.hstack([np.zeros((1, n)), np.eye(1)])      # [x; u] -> u

    def slope(S):  # the slope at stage state S[x;u] with u held
        return F @ S + G @ E_u

    S1 = E_x
    K1 = slope(S1)
    S2 = E_x + 0.5 * h * K1
    K2 = slope(S2)
    S3 = E_x + 0.5 * h * K2
    K3 = slope(S3)
    S4 = E_x + h * K3
    K4 = slope(S4)
    step = E_x + h / 6 * (K1 + 2 * K2 + 2 * K3 + K4)
    return step[:, :n], step[:, n:], [S1, S2, S3, S4], E_u


class DiscreteDoubleIntegrator:
    """J(U) = ½ Uᵀ H U + cᵀ U + c0 and the node states X = M U + X0, exactly.

    Parameters
    ----------
    T : float
        Duration, seconds.
    N : int
        Steps.
    x0 : array_like, shape (2,)
    Qx : array_like, shape (2, 2)
    Qu : float
    qx : array_like, shape (2,), optional
        A linear running cost qxᵀx beside the quadratic terms.
    """

    def __init__(self, T: float, N: int, x0, Qx, Qu: float, qx=None) -> None:
        h = T / N
        A, B, stages, E_u = rk4_stage_maps(h)
        x0 = np.asarray(x0, float)
        Qx = np.asarray(Qx, float)
        # node k's state: X0[k] + M[k] @ U
        M = np.zeros((N + 1, 2, N))
        X0 = np.zeros((N + 1, 2))
        X0[0] = x0
        for k in range(N):
            M[k + 1] = A @ M[k]
            M[k + 1][:, k:k + 1] += B
            X0[k + 1] = A @ X0[k]
        # per-step cost ½ zᵀ W z of z = [x_k; u_k], RK4's quadrature of L on its stages
        W = np.zeros((3, 3))
        lin = np.zeros(3)
        qx = np.zeros(2) if qx is None else np.asarray(qx, float)
        for weight, S in zip((1, 2, 2, 1), stages):
            W += h / 6 * weight * (S.T @ Qx @ S + Qu * E_u.T @ E_u)
            lin += h / 6 * weight * (S.T @ qx)
        H = np.zeros((N, N))
        c = np.zeros(N)
        c0 = 0.0
        for k in range(N):
            Z = np.vstack([M[k], np.eye(N)[k:k + 1]])       # z_k = Z U + z0
            z0 = np.concatenate([X0[k], [0.0]])
            H += Z.T @ W @ Z
            c += Z.T @ (W @ z0 + lin)
            c0 += 0.5 * z0 @ W @ z0 + lin @ z0
        self.H, self.c, self.c0, self.M, self.X0, self.N, self.h = H, c, c0, M, X0, N, h

    def cost(self, U) -> float:
        U = np.asarray(U, float)
        return float(0.5 * U @ self.H @ U + self.c @ U + self.c0)

    def gradient(self, U) -> np.ndarray:
        return self.H @ np.asarray(U, float) + self.c

    def states(self, U) -> np.ndarray:
        """Node states, shape (N + 1, 2)."""
        return self.X0 + np.einsum("kin,n->ki", self.M, np.asarray(U, float))

    def node_controls(self, U) -> np.ndarray:
        """The control at every node: u_k at k < N, the last one again at N."""
        U = np.asarray(U, float)
        return np.concatenate([U, U[-1:]])

    def kkt_terminal(self, target) -> tuple[np.ndarray, np.ndarray]:
        """Minimiser of J subject to x_N = target: the KKT system solved directly.

        Returns
        -------
        U : ndarray, shape (N,)
        nu : ndarray, shape (2,)
            The multipliers of x_N - target = 0 (dJ/d target = -nu).
        """
        C = self.M[-1]
        d = np.asarray(target, float) - self.X0[-1]
        N = self.N
        K = np.block([[self.H, C.T], [C, np.zeros((2, 2))]])
        sol = np.linalg.solve(K, np.concatenate([-self.c, d]))
        return sol[:N], sol[N:]
