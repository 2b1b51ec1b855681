"""The reference backend: RK4 and its discrete adjoint in numpy.

Every array carries a leading batch axis B, so one sweep evaluates many
trajectories at once (line-search trial points, parameter sweeps,
multi-start).  This is the reference every other backend is tested against.

Forward, one step of phase i (section 2 of the contract), u held on the step::

    k_s = f(X_s, u, t + c_s h),  l_s = L(X_s, u, t + c_s h),
    X_1 = x, X_2 = x + h/2 k_1, X_3 = x + h/2 k_2, X_4 = x + h k_3,
    x⁺ = x + h/6 Σ b_s k_s,      q⁺ = q + h/6 Σ b_s l_s.

Backward, the adjoint of exactly that map: with λ⁺ the adjoint of x⁺ (the
adjoint of q is 1 throughout, since J = q(t_P) + ...), k̄_s = h b_s/6 λ⁺ and
l̄_s = h b_s/6; then for s = 4..1, X̄_s = f_xᵀ k̄_s + L_x l̄_s, ū += f_uᵀ k̄_s +
L_u l̄_s, k̄_{s-1} += a_s h X̄_s, and λ = λ⁺ + Σ_s X̄_s.  The adjoints of the
step h and of the phase's start time are accumulated alongside, which is
what makes dJ/dT_i exact.  At each phase end λ jumps by ∇_x Φ_i (the MPDopt
paper's eq. 17).

A phase with a reset (section 7) starts at x_start = R(x⁻, t_s) of the previous
phase's end state x⁻ at the switch time t_s (that phase's end): the adjoint
passes the switch as λ⁻ = R_xᵀ λ⁺ and adds R_tᵀ λ⁺ to the adjoint of the
phase's start time, which every earlier duration moves.

Node terms (:class:`~mpdopt_cli.backends.base.NodeTerms`) are evaluated by
their hook between the two sweeps, on every trajectory's node states, and
their seeds enter the adjoint at every node: λ_k += ∂c/∂x_k before step
k - 1's adjoint.
"""

from __future__ import annotations

import numpy as np

from .base import (Backend, Evaluation, duration_gradient, failure_point, node_seeds,
                   node_time_adjoints, node_time_grid)
from .tableau import RK4

# RK4's coefficients as floats: the stage input X_s = x + A_s h k_{s-1} at
# t + C_s h, the step x + h/D Σ W_s k_s (the arithmetic of every backend).
_A, _C, _W, _D = RK4.coupling, RK4.nodes, RK4.weights, RK4.denominator
_STAGES = RK4.stages


def _phase_forward(ph, x_start, U, p, t_start, h):
    """Forward sweep of one phase for a batch.

    Parameters
    ----------
    x_start : (B, n); U : (B, N, m); t_start, h : (B,)

    Returns
    -------
    X : (N+1, B, n) node states; S, K : (N, 4, B, n) stage inputs and slopes;
    Ls : (N, 4, B) stage running costs; q : (B,) running cost of the phase.
    """
    B, N = U.shape[0], U.shape[1]
    n = x_start.shape[1]
    dtype = np.result_type(x_start, U, h, p)
    X = np.empty((N + 1, B, n), dtype)
    S = np.empty((N, _STAGES, B, n), dtype)
    K = np.empty((N, _STAGES, B, n), dtype)
    Ls = np.empty((N, _STAGES, B), dtype)
    X[0] = x_start
    q = np.zeros(B, dtype)
    hh = h[:, None]
    for k in range(N):
        x, u = X[k], U[:, k]
        t = t_start + k * h
        xs = x
        acc = np.zeros_like(x)
        lacc = np.zeros(B, dtype)
        for s in range(_STAGES):
            if s:
                xs = x + _A[s] * hh * K[k, s - 1]
            S[k, s] = xs
            K[k, s], Ls[k, s] = ph.rhs(xs, u, p, t + _C[s] * h)
            acc += _W[s] * K[k, s]
            lacc += _W[s] * Ls[k, s]
        X[k + 1] = x + hh / _D * acc
        q += h / _D * lacc
    return X, S, K, Ls, q


def _phase_backward(ph, S, K, Ls, U, p, t_start, h, lam, seed=None):
    """Adjoint sweep of one phase.

    Parameters
    ----------
    lam : (B, n)
        Adjoint of the phase's last node state (∇Φ_i already added).
    seed : (N+1, B, n), optional
        ∂c/∂x_k of node terms at every node, added to λ_k as the sweep
        reaches node k (node N's before step N - 1, node 0's last).

    Returns
    -------
    lam : (B, n) adjoint of the phase's first node state; gU : (B, N, m);
    hbar, sbar : (B,) adjoints of the step h and of the phase start time.
    """
    N = U.shape[1]
    B = U.shape[0]
    gU = np.zeros(U.shape, np.result_type(U, lam))
    hbar = np.zeros(B, lam.dtype)
    sbar = np.zeros(B, lam.dtype)
    hh = h[:, None]
    for k in range(N - 1, -1, -1):
        u = U[:, k]
        if seed is not None:
            lam = lam + seed[k + 1]
        # x⁺ = x + h/6 Σ b_s k_s and q⁺ = q + h/6 Σ b_s l_s depend on h directly.
        hbar += sum(_W[s] / _D * ((K[k, s] * lam).sum(-1) + Ls[k, s]) for s in range(_STAGES))
        kbar = [_W[s] / _D * hh * lam for s in range(_STAGES)]
        lbar = [_W[s] / _D * h for s in range(_STAGES)]
        lam_new = lam.copy()
        gu = np.zeros_like(gU[:, k])
        for s in range(_STAGES - 1, -1, -1):
            ts = t_start + (k + _C[s]) * h
            fx, fu, ft, Lx, Lu, Lt = ph.jac(S[k, s], u, p, ts)
            Xb = np.einsum("bij,bi->bj", fx, kbar[s]) + Lx * lbar[s][:, None]
            gu += np.einsum("bij,bi->bj", fu, kbar[s]) + Lu * lbar[s][:, None]
            tb = (ft * kbar[s]).sum(-1) + Lt * lbar[s]
            sbar += tb
            hbar += (k + _C[s]) * tb
            lam_new += Xb
            if s:
                kbar[s - 1] = kbar[s - 1] + _A[s] * hh * Xb
                hbar += _A[s] * (K[k, s - 1] * Xb).sum(-1)
        gU[:, k] = gu
        lam = lam_new
    if seed is not None:
        lam = lam + seed[0]
    return lam, gU, hbar, sbar


class NumpyBackend(Backend):
    """Reference backend in numpy, batched over trajectories."""

    name = "numpy"
    complex_ok = True  # numpy's arithmetic: every sweep runs in complex too

    def evaluate(self, controls, durations, p=None, *, gradient=True, node_terms=None):
        batch = [np.asarray(c)[None] for c in controls]
        T = np.asarray(durations)
        ev = self.evaluate_batch(batch, T[None], p, gradient=gradient, node_terms=node_terms)
        return row(ev, 0, T, self.model, gradient=gradient, t0=self.t0)

    def evaluate_batch(self, controls, durations, p=None, *, gradient=True,
                       x0=None, t0=None, node_terms=None) -> Evaluation:
        """Evaluate B trajectories at once.

        Parameters
        ----------
        controls : list of ndarray, each (B, N_i, m)
            The step counts N_i are those of the arrays (the backend's own
            by default, any for a batch of restarted solves).
        durations : ndarray, shape (B, P)
        p : ndarray, shape (n_p,) or (B, n_p), optional
            Parameters shared by the batch, or one row per trajectory.
        x0 : ndarray, shape (n,) or (B, n), optional
            Initial states (default the backend's).
        t0 : float or ndarray, shape (B,), optional
            Absolute start times (default the backend's).
        node_terms : NodeHook or list of (NodeHook or None), optional
            Node terms of every trajectory, or one hook per row.

        Returns
        -------
        Evaluation
            With ``cost`` of shape (B,), ``grad_u`` each (B, N_i, m),
            ``grad_T`` (B, P), ``states`` each (N_i + 1, B, n); no ``failure``
            (:func:`row` finds each trajectory's own).
        """
        model = self.model
        p_rows = model.p if p is None else np.asarray(p)
        p = p_rows.T if p_rows.ndim == 2 else p_rows
        # (The generated callables read p[j]: with one row per trajectory
        # that is the (B,) column, which broadcasts like x[..., j].)
        T = np.asarray(durations)
        B = T.shape[0]
        dtype = np.result_type(T, p, *controls)
        x = np.broadcast_to(self.x0 if x0 is None else x0, (B, model.n)).astype(dtype)
        t0 = np.broadcast_to(np.asarray(self.t0 if t0 is None else t0, float), (B,))
        t0 = t0.astype(np.result_type(T.dtype, float))
        tapes, running, point, residuals = [], [], [], []
        with np.errstate(all="ignore"):
            for i, ph in enumerate(model.phases):
                h = T[:, i] / controls[i].shape[1]
                jump = None
                if i and ph.reset is not None:
                    x, Rx, Rt = ph.reset(x, controls[i][:, 0], p, t0)
                    jump = (Rx, Rt)
                X, S, K, Ls, q = _phase_forward(ph, x, controls[i], p, t0, h)
                t_end = t0 + T[:, i]
                Phi, res = ph.point(X[-1], controls[i][:, -1], p, t_end)
                tapes.append((X, S, K, Ls, t0, h, t_end, jump))
                running.append(q)
                point.append(Phi)
                residuals.append(res)
                x, t0 = X[-1], t_end
            running_arr = np.stack(running, axis=-1)
            point_arr = np.stack(point, axis=-1)
            cost = (running_arr.sum(-1) + point_arr.sum(-1)
                    + model.symbolic.time_weight * T.sum(-1))
            # A state that blew up is never a finite J, whatever L sees.
            finite_x = np.stack([np.isfinite(t[0]).all(axis=(0, 2)) for t in tapes]).all(axis=0)
            seeds = None
            if node_terms is not None:
                node_cost, seeds = self._node_terms(node_terms, tapes, controls, p_rows, T,
                                                    finite_x, dtype)
                cost = cost + node_cost
            if not np.iscomplexobj(cost):
                cost = np.where(np.isfinite(cost) & finite_x, cost, np.inf)
            ev = Evaluation(cost=cost, states=[t[0] for t in tapes], running=running_arr,
                            point=point_arr, residuals=residuals)
            if gradient:
                self._adjoint(ev, tapes, controls, p, T, seeds)
        return ev

    def _node_terms(self, hooks, tapes, controls, p_rows, T, finite_x, dtype):
        """Run the node hook of every trajectory on its forward sweep.

        Returns
        -------
        cost : ndarray, shape (B,)
            The hooks' costs (NaN for a trajectory that is not finite: the
            hook is not run on it).
        seeds : (dx, du, hbar, sbar)
            dx per phase (N_i + 1, B, n), du per phase (B, N_i, m), and the
            node times' adjoints of each phase's step and start, (B, P).
        """
        model = self.model
        B, P = T.shape[0], len(model.phases)
        steps = [c.shape[1] for c in controls]
        if callable(hooks):
            hooks = [hooks] * B
        cost = np.zeros(B, dtype)
        dx = [np.zeros((N + 1, B, model.n), dtype) for N in steps]
        du = [np.zeros((B, N, model.m), dtype) for N in steps]
        hbar, sbar = np.zeros((B, P), dtype), np.zeros((B, P), dtype)
        for b, hook in enumerate(hooks):
            if hook is None:
                continue
            if not finite_x[b]:
                cost[b] = np.nan
                continue
            pb = p_rows[b] if p_rows.ndim == 2 else p_rows
            times = [node_time_grid(tape[4][b], T[b, i], N)
                     for i, (tape, N) in enumerate(zip(tapes, steps))]
            terms = hook([tape[0][:, b] for tape in tapes], [c[b] for c in controls], times, pb)
            tdx, tdu, tdt = node_seeds(terms, steps, model.n, model.m)
            cost[b] = terms.cost
            for i in range(P):
                dx[i][:, b] = tdx[i]
                du[i][b] = tdu[i]
            hbar[b], sbar[b] = node_time_adjoints(tdt)
        return cost, (dx, du, hbar, sbar)

    def _adjoint(self, ev, tapes, controls, p, T, seeds=None):
        model = self.model
        P = len(model.phases)
        B = T.shape[0]
        dtype = np.result_type(T, p, *controls)
        lam = np.zeros((B, model.n), dtype)
        grads = [None] * P
        hbar, sbar, ebar = (np.zeros((B, P), dtype) for _ in range(3))
        for i in range(P - 1, -1, -1):
            ph = model.phases[i]
            X, S, K, Ls, t0, h, t_end, jump = tapes[i]
            U = controls[i]
            Phi_x, Phi_u, Phi_t = ph.point_grad(X[-1], U[:, -1], p, t_end)
            lam = lam + Phi_x  # the adjoint's jump at the phase end (eq. 17)
            lam, gU, hb, sb = _phase_backward(ph, S, K, Ls, U, p, t0, h, lam,
                                              seed=None if seeds is None else seeds[0][i])
            gU[:, -1] += Phi_u
            if seeds is not None:
                gU = gU + seeds[1][i]
                hb, sb = hb + seeds[2][:, i], sb + seeds[3][:, i]
            if jump is not None:
                # Through the reset x_start = R(x⁻, t_s): t_s is this phase's start.
                Rx, Rt = jump
                sb = sb + (Rt * lam).sum(-1)
                lam = np.einsum("bij,bi->bj", Rx, lam)
            grads[i] = gU
            hbar[:, i], sbar[:, i], ebar[:, i] = hb, sb, Phi_t
        steps = np.array([c.shape[1] for c in controls], float)
        ev.grad_T = duration_gradient(hbar, sbar, ebar, steps, model.symbolic.time_weight)
        ev.grad_u = grads


def row(ev: Evaluation, b: int, durations: np.ndarray, model, *,
        gradient: bool = True, t0: float = 0.0) -> Evaluation:
    """Trajectory ``b`` of a batched evaluation, as :meth:`NumpyBackend.evaluate` returns it.

    Parameters
    ----------
    ev : Evaluation
        From :meth:`NumpyBackend.evaluate_batch`.
    durations : ndarray, shape (P,)
        That trajectory's phase durations (to place its failure in time).
    gradient : bool
        Whether to include the gradient (None otherwise).
    t0 : float
        That trajectory's start time (absolute, seconds).
    """
    states = [s[:, b] for s in ev.states]
    failure = None
    for ph, X, T in zip(model.phases, states, durations):
        if not np.isfinite(X).all():
            failure = failure_point(X.real, float(np.real(t0)), float(np.real(T / (len(X) - 1))),
                                    ph.name)
            break
        t0 = t0 + T
    keep = gradient and ev.grad_u is not None
    return Evaluation(
        cost=ev.cost[b], states=states, running=ev.running[b],
        point=ev.point[b], residuals=[r[b] for r in ev.residuals],
        grad_u=[g[b] for g in ev.grad_u] if keep else None,
        grad_T=ev.grad_T[b] if keep else None, failure=failure)
