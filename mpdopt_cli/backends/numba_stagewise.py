"""Stagewise derivatives, a Riccati recursion and a feedback rollout (numba).

What the ``ddp`` method (:mod:`mpdopt_cli.optimize.ddp`) needs beyond one
sweep, generated per model into a second module beside the sweep's (it
imports that module's phase functions and RK4 kernels, so both integrate
with the very same arithmetic):

``stage_data``
    For every step k of the horizon, the RK4 step map x_{k+1} = F_k(x_k, u_k)
    linearised, A_k = ∂F/∂x and B_k = ∂F/∂u, and the Hessian of the step's
    Hamiltonian H_k = ℓ_k + Φ_k + λ_{k+1}ᵀF_k with respect to (x_k, u_k),
    where ℓ_k is the step's quadrature of L, Φ_k the point cost when step k
    ends a phase (a function of F_k(x_k, u_k) and u_k) and λ_{k+1} the
    adjoint of the nominal trajectory.  Each column is one complex step
    (ε = 1e-30) through one RK4 step and its discrete adjoint, so A, B and
    ∇²H are exact to round-off, not differenced.  The real parts give λ_k
    and dJ/du_k.
``riccati`` (:mod:`.riccati`, the same for every model)
    The backward recursion of the stagewise Newton step (Dunn & Bertsekas,
    JOTA 1989): the quadratic model Σ_k g_kᵀδu_k + ½ [δx; δu]ᵀ∇²H_k[δx; δu]
    on the linearised dynamics δx_{k+1} = A_k δx_k + B_k δu_k, δx_0 = 0,
    minimised by δu_k = k_k + K_k δx_k, with ∇²H_k + δI where the caller
    asks for a shift, on the controls not held at a bound.
``rollout``
    The nonlinear forward pass u_k = clip(ū_k + α k_k + K_k (x_k − x̄_k)),
    returning J of the new trajectory with the arithmetic of the sweep.
"""

from __future__ import annotations

import importlib.util
import sys

import numpy as np

from ..cache import cache_dir, write_text
from ..symbolic.codegen import source_hash
from ..symbolic.compile import second_order_source
from .numba_backend import residual_offsets
from .riccati import riccati

_PHASE = '''
@njit(cache=True)
def stage_data_{i}(X, U, p, T, nth, lam, A, B, H, gu, gx):
    # X (N+1, n), U (N, m): the phase's nominal nodes and inputs; T (P,): all
    # phase durations.  nth: 0, or P when the durations are states of the
    # recursion (directions and rows ordered x, T, u).  lam (n,): the adjoint
    # just after the phase's end, before its point-cost jump; overwritten
    # with the adjoint at the phase's start.
    N = U.shape[0]
    n = X.shape[1]
    m = U.shape[1]
    na = n + nth
    eps = 1e-30
    cdt = np.complex128
    pc = p.astype(cdt)
    Tc = np.empty(T.shape[0], cdt)
    gth = np.empty(max(nth, 1), cdt)
    xc = np.empty(n, cdt)
    uc = np.empty((1, m), cdt)
    Xc = np.empty((2, n), cdt)
    S = np.empty((1, 4, n), cdt)
    Kc = np.empty((1, 4, n), cdt)
    Ls = np.empty((1, 4), cdt)
    lamc = np.empty(n, cdt)
    gUc = np.empty((1, m), cdt)
    Phx = np.empty(n, cdt)
    Phu = np.empty(m, cdt)
    lam_new = np.empty(n)
    # backward_ws_{i}'s work arrays, allocated once for all steps
    w_fx = np.empty((n, n), cdt)
    w_fu = np.empty((n, m), cdt)
    w_ft = np.empty(n, cdt)
    w_Lx = np.empty(n, cdt)
    w_Lu = np.empty(m, cdt)
    w_kbar = np.empty((4, n), cdt)
    w_Xb = np.empty(n, cdt)
    w_lam = np.empty(n, cdt)
    for k in range(N - 1, -1, -1):
        for d in range(na + m):
            for j in range(T.shape[0]):
                Tc[j] = T[j]
            for j in range(n):
                xc[j] = X[k, j]
            for r in range(m):
                uc[0, r] = U[k, r]
            if d < n:
                xc[d] += 1j * eps
            elif d < na:
                Tc[d - n] += 1j * eps
            else:
                uc[0, d - na] += 1j * eps
            # h = T_i / N_i, the step's start t0_i + k h, the phase's end t0_i + T_i
            t0c = 0.0 * Tc[0]
            for j in range({i}):
                t0c += Tc[j]
            hc = Tc[{i}] / N
            tk = t0c + k * hc
            tec = t0c + Tc[{i}]
            forward_{i}(xc, uc, pc, tk, hc, Xc, S, Kc, Ls)
            for j in range(n):
                col = Xc[1, j].imag / eps
                if d < na:
                    A[k, j, d] = col
                else:
                    B[k, j, d - na] = col
            for j in range(n):
                lamc[j] = lam[j]
            for r in range(m):
                gUc[0, r] = 0.0
            eb = 0.0 * Tc[0]
            if k == N - 1:
                eb = point_grad_{i}(Xc[1], uc[0], pc, tec, Phx, Phu)
                for j in range(n):
                    lamc[j] += Phx[j]
            hb, sb = backward_ws_{i}(S, Kc, Ls, uc, pc, tk, hc, lamc, gUc, w_fx, w_fu, w_ft,
                                     w_Lx, w_Lu, w_kbar, w_Xb, w_lam)
            if k == N - 1:
                for r in range(m):
                    gUc[0, r] += Phu[r]
            # ∂H_k/∂T_j through h (j = i), the step's start (j <= i) and the end time
            for j in range(nth):
                g = 0.0 * Tc[0]
                if j == {i}:
                    g += (hb + k * sb) / N
                elif j < {i}:
                    g += sb
                if j <= {i}:
                    g += eb
                gth[j] = g
            for j in range(n):
                H[k, j, d] = lamc[j].imag / eps
            for j in range(nth):
                H[k, n + j, d] = gth[j].imag / eps
            for r in range(m):
                H[k, na + r, d] = gUc[0, r].imag / eps
            if d == 0:
                for j in range(n):
                    lam_new[j] = lamc[j].real
                for r in range(m):
                    gu[k, r] = gUc[0, r].real
                for j in range(nth):
                    gx[k, n + j] = gth[j].real
        for j in range(n):
            lam[j] = lam_new[j]
'''
_REAL = '''
@njit(cache=True)
def stage_real_{i}(X, U, p, T, nth, lam, A, B, H, gu, gx):
    # stage_data_{i} in real arithmetic, from the symbolic second derivatives.
    # Variables v = (x, T, u) (T only when nth = P), node inputs q = (z, u, t).
    # Per step: the RK4 stages forward with their Jacobians, carried as
    # tangents D_s = dq_s/dv; the step's adjoint back (backward_{i}'s
    # arithmetic on the stored Jacobians), which gives k̄_s, L̄_s (adjoints of
    # stage s's outputs) and z̄_s (of its input); then the Hessian of the step
    # Hamiltonian as a sum over its nonlinear nodes:
    # Σ_s D_sᵀ ∇²_q(k̄_sᵀf + L̄_s L) D_s + D_Fᵀ ∇²_q Φ D_F (at the phase's end),
    # plus, with durations, the products with h = T_i/N (z_s = x + c h k,
    # F = x + h/6 Σ w k, ℓ = h/6 Σ w L), each adding its adjoint-weighted
    # tangent to the T_i row and column.
    N = U.shape[0]
    n = X.shape[1]
    m = U.shape[1]
    na = n + nth
    nv = na + m
    nq = n + m + 1
    npar = p.shape[0]
    t0 = 0.0
    for j in range({i}):
        t0 += T[j]
    h = T[{i}] / N
    te = t0 + T[{i}]
    uc = np.empty((1, m))
    Xs = np.empty((2, n))
    S = np.empty((1, 4, n))
    Kc = np.empty((1, 4, n))
    Ls = np.empty((1, 4))
    lamc = np.empty(n)
    Phx = np.empty(n)
    Phu = np.empty(m)
    fx = np.empty((4, n, n))
    fu = np.empty((4, n, m))
    ft = np.empty((4, n))
    Lx = np.empty((4, n))
    Lu = np.empty((4, m))
    Lt = np.empty(4)
    kbar = np.empty((4, n))
    Xb = np.empty((4, n))
    gk = np.empty(m)
    dK = np.empty((4, n, nv))
    Ds = np.zeros((4, nq, nv))
    DF = np.zeros((nq, nv))
    for r in range(m):
        DF[n + r, na + r] = 1.0
        for s in range(4):
            Ds[s, n + r, na + r] = 1.0
    if nth > 0:  # the end time t0 + T_i
        for j in range({i} + 1):
            DF[n + m, n + j] = 1.0
    tv = np.empty(nv)
    pw = np.empty(npar + n + 1)
    for j in range(npar):
        pw[j] = p[j]
    Hs = np.empty((nq, nq))
    HD = np.empty((nq, nv))
    Hk = np.empty((nv, nv))
    for k in range(N - 1, -1, -1):
        for r in range(m):
            uc[0, r] = U[k, r]
        u = uc[0]
        tk = t0 + k * h
        forward_{i}(X[k], uc, p, tk, h, Xs, S, Kc, Ls)
        for s in range(4):
            c = 0.0 if s == 0 else (1.0 if s == 3 else 0.5)
            D = Ds[s]
            for j in range(n):  # dz_s = dx + c (h dk_(s-1) + k_(s-1) dh)
                for b in range(nv):
                    D[j, b] = 1.0 if b == j else 0.0
                    if s > 0:
                        D[j, b] += c * h * dK[s - 1, j, b]
                if s > 0 and nth > 0:
                    D[j, n + {i}] += c * Kc[0, s - 1, j] / N
            if nth > 0:  # t_s = t0 + (k + c) h
                for j in range({i}):
                    D[n + m, n + j] = 1.0
                D[n + m, n + {i}] = (k + c) / N
            Lt[s] = jac_{i}(S[0, s], u, p, tk + c * h, fx[s], fu[s], ft[s], Lx[s], Lu[s])
            for j in range(n):
                for b in range(nv):
                    acc = ft[s, j] * D[n + m, b]
                    for r in range(n):
                        acc += fx[s, j, r] * D[r, b]
                    if b >= na:
                        acc += fu[s, j, b - na]
                    dK[s, j, b] = acc
        # dF = [I 0 0] + h/6 Σ w_s dk_s + (1/6) Σ w_s k_s dh: the step's A and B
        for j in range(n):
            for b in range(nv):
                v = (1.0 if b == j else 0.0) + h / 6.0 * (
                    dK[0, j, b] + 2.0 * dK[1, j, b] + 2.0 * dK[2, j, b] + dK[3, j, b])
                if nth > 0 and b == n + {i}:
                    v += (Kc[0, 0, j] + 2.0 * Kc[0, 1, j] + 2.0 * Kc[0, 2, j]
                          + Kc[0, 3, j]) / (6.0 * N)
                DF[j, b] = v
                if b < na:
                    A[k, j, b] = v
                else:
                    B[k, j, b - na] = v
        for j in range(n):
            lamc[j] = lam[j]
        for r in range(m):
            gk[r] = 0.0
        eb = 0.0
        if k == N - 1:
            eb = point_grad_{i}(Xs[1], u, p, te, Phx, Phu)
            for j in range(n):
                lamc[j] += Phx[j]
            for r in range(m):
                gk[r] = Phu[r]
        # the adjoint of the step (backward_{i}); lamc is λ' = ∂/∂F
        hbar = 0.0
        sbar = 0.0
        for s in range(4):
            w = 1.0 if (s == 0 or s == 3) else 2.0
            acc = Ls[0, s]
            for j in range(n):
                acc += Kc[0, s, j] * lamc[j]
                kbar[s, j] = w / 6.0 * h * lamc[j]
            hbar += w / 6.0 * acc
        for j in range(n):
            lam[j] = lamc[j]
        for s in range(3, -1, -1):
            w = 1.0 if (s == 0 or s == 3) else 2.0
            c = 0.0 if s == 0 else (1.0 if s == 3 else 0.5)
            lb = w / 6.0 * h
            tb = Lt[s] * lb
            for j in range(n):
                tb += ft[s, j] * kbar[s, j]
                acc = Lx[s, j] * lb
                for r in range(n):
                    acc += fx[s, r, j] * kbar[s, r]
                Xb[s, j] = acc
            for c2 in range(m):
                acc = Lu[s, c2] * lb
                for r in range(n):
                    acc += fu[s, r, c2] * kbar[s, r]
                gk[c2] += acc
            sbar += tb
            hbar += c * tb
            for j in range(n):
                lam[j] += Xb[s, j]
            if s > 0:
                a = 1.0 if s == 3 else 0.5
                for j in range(n):
                    kbar[s - 1, j] += a * h * Xb[s, j]
                    hbar += a * Kc[0, s - 1, j] * Xb[s, j]
        # ∂H_k/∂T_j through h (j = i), the step's start (j < i) and the end time
        for j in range(nth):
            g = 0.0
            if j == {i}:
                g += (hbar + k * sbar) / N
            elif j < {i}:
                g += sbar
            if j <= {i}:
                g += eb
            gx[k, n + j] = g
        for a in range(nv):
            for b in range(nv):
                Hk[a, b] = 0.0
        for s in range(4):
            c = 0.0 if s == 0 else (1.0 if s == 3 else 0.5)
            w = 1.0 if (s == 0 or s == 3) else 2.0
            for j in range(n):
                pw[npar + j] = kbar[s, j]
            pw[npar + n] = w / 6.0 * h
            if ACT_HESS_{i}.shape[0] > 0:
                hess_{i}(S[0, s], u, pw, tk + c * h, Hs)
                _congruence(Hs, Ds[s], ACT_HESS_{i}, HD, Hk)
        if k == N - 1 and ACT_POINT_HESS_{i}.shape[0] > 0:
            point_hess_{i}(Xs[1], u, p, te, Hs)
            _congruence(Hs, DF, ACT_POINT_HESS_{i}, HD, Hk)
        if nth > 0:
            # the products with h: tv = Σ_s>0 c_s z̄_sᵀdk_(s-1) + Σ_s w_s/6 (λ'ᵀdk_s + dL_s)
            for b in range(nv):
                acc = 0.0
                for s in range(4):
                    c = 0.0 if s == 0 else (1.0 if s == 3 else 0.5)
                    w = 1.0 if (s == 0 or s == 3) else 2.0
                    dl = Lt[s] * Ds[s, n + m, b]
                    if b >= na:
                        dl += Lu[s, b - na]
                    for j in range(n):
                        dl += Lx[s, j] * Ds[s, j, b] + lamc[j] * dK[s, j, b]
                        if s > 0:
                            acc += c * Xb[s, j] * dK[s - 1, j, b]
                    acc += w / 6.0 * dl
                tv[b] = acc / N
            ci = n + {i}
            for b in range(nv):
                if b >= ci:
                    Hk[ci, b] += tv[b]
                if b <= ci:
                    Hk[b, ci] += tv[b]
        for a in range(nv):
            for b in range(a, nv):
                H[k, a, b] = Hk[a, b]
                H[k, b, a] = Hk[a, b]
        for r in range(m):
            gu[k, r] = gk[r]
'''

_CONGRUENCE = '''
@njit(cache=True)
def _congruence(Hs, D, act, HD, out):
    # The upper triangle of out (nv, nv) += D_aᵀ Hs D_a, where Hs (na, na) is a
    # node's Hessian on its active block, act (na,) the block's rows of
    # D (nq, nv) and D_a = D[act]; zero entries skipped (tangents are sparse
    # too).  HD (>= na, nv) is work space.
    na = act.shape[0]
    nv = D.shape[1]
    for a in range(na):
        for b in range(nv):
            HD[a, b] = 0.0
        for r in range(na):
            hv = Hs[a, r]
            if hv != 0.0:
                row = act[r]
                for b in range(nv):
                    HD[a, b] += hv * D[row, b]
    for r in range(na):
        row = act[r]
        for a in range(nv):
            dv = D[row, a]
            if dv != 0.0:
                for b in range(a, nv):
                    out[a, b] += dv * HD[r, b]
'''


def _horizon_source(model) -> str:
    """``stage_data`` and ``rollout`` over all phases (unrolled, like ``sweep``)."""
    P = len(model.phases)
    r = residual_offsets(model)
    data = ["@njit(cache=True)",
            "def stage_data(X, U, p, T, offs, nth, A, B, H, gu, gx):",
            "    lam = np.zeros(X.shape[1])"]
    for i in range(P - 1, -1, -1):
        data += [f"    a, b = offs[{i}], offs[{i + 1}]",
                 f"    stage_data_{i}(X[a + {i}:b + {i + 1}], U[a:b], p, T, nth, lam, A[a:b], "
                 "B[a:b], H[a:b], gu[a:b], gx[a:b])"]
    data.append("    return lam")
    data += ["", "", "@njit(cache=True)",
             "def stage_data_real(X, U, p, T, offs, nth, A, B, H, gu, gx):",
             "    lam = np.zeros(X.shape[1])"]
    for i in range(P - 1, -1, -1):
        data += [f"    a, b = offs[{i}], offs[{i + 1}]",
                 f"    stage_real_{i}(X[a + {i}:b + {i + 1}], U[a:b], p, T, nth, lam, A[a:b], "
                 "B[a:b], H[a:b], gu[a:b], gx[a:b])"]
    data.append("    return lam")
    roll = ["@njit(cache=True)",
            "def rollout(x0, Ub, Xb, kff, Kfb, alpha, p, T, dT, offs, lo, hi, tw, Un, X, res):",
            "    n = x0.shape[0]", "    m = Ub.shape[1]", "    ub = np.empty((1, m))",
            "    J = 0.0", "    t0 = 0.0"]
    for i in range(P):
        prev = "x0" if i == 0 else f"X[offs[{i}] + {i - 1}]"
        roll += [
            f"    a, b = offs[{i}], offs[{i + 1}]",
            f"    h = T[{i}] / (b - a)",
            "    for j in range(n):",
            f"        X[a + {i}, j] = {prev}[j]",
            "    q = 0.0",
            "    for k in range(b - a):",
            f"        node = a + {i} + k",
            "        for r in range(m):",
            "            du = alpha * kff[a + k, r]",
            "            for j in range(Kfb.shape[2] - n):",
            "                du += Kfb[a + k, r, n + j] * dT[j]",
            "            for j in range(n):",
            "                du += Kfb[a + k, r, j] * (X[node, j] - Xb[node, j])",
            "            u = min(max(Ub[a + k, r] + du, lo[r]), hi[r])",
            "            Un[a + k, r] = u",
            "            ub[0, r] = u",
            f"        q += forward_nt_{i}(X[node], ub, p, t0 + k * h, h, X[node:node + 2])",
            f"    te = t0 + T[{i}]",
            f"    Phi = point_{i}(X[b + {i}], Un[b - 1], p, te, res[{r[i]}:{r[i + 1]}])",
            f"    J += q + Phi + tw * T[{i}]",
            "    t0 = te",
        ]
    roll.append("    return J")
    return "\n".join(data) + "\n\n\n" + "\n".join(roll) + "\n"


def module_source(model, sweep_module: str) -> str:
    """The generated module; ``sweep_module`` is the name of the sweep's module."""
    P = len(model.phases)
    names = [f"{f}_{i}" for i in range(P)
             for f in ("forward", "forward_nt", "backward_ws", "jac", "point", "point_grad")]
    header = ('"""Generated by mpdopt from a compiled model; safe to delete."""\n'
              "import math\nimport numpy\nimport numpy as np\nfrom numba import njit\n"
              f"from {sweep_module} import {', '.join(names)}\n")
    second, active = second_order_source(model)
    second = second.replace("def ", "@njit(cache=True)\ndef ")
    # the Hessians' active blocks, as constants of the compiled code
    second += "".join(f"\nACT_{name.upper()} = np.array({idx!r}, dtype=np.int64)\n"
                      for name, idx in active.items())
    phases = "".join(_PHASE.format(i=i) + _REAL.format(i=i) for i in range(P))
    return (header + "\n\n" + second + "\n" + _CONGRUENCE + phases + "\n\n"
            + _horizon_source(model))


def load_module(model, sweep_module):
    """Import (compile, or load from numba's cache) the stagewise module.

    Parameters
    ----------
    model : CompiledModel
    sweep_module : module
        The sweep's generated module (:func:`.numba_backend.load_module`).
    """
    source = module_source(model, sweep_module.__name__)
    name = f"mpdopt_ddp_{source_hash(source)}"
    path = cache_dir() / f"{name}.py"
    if not path.exists() or path.read_text() != source:
        path = write_text(f"{name}.py", source)
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    sys.modules[name] = module
    return module


class Stagewise:
    """The stagewise kernels of one model with their buffers.

    Parameters
    ----------
    model : CompiledModel
    sweep_module : module
        The generated sweep module whose functions the kernels call.
    durations : bool
        Carry the P phase durations as extra states of the recursion
        (constant along the horizon, free at the start), so that a Newton
        step also moves them.
    """

    def __init__(self, model, sweep_module, durations: bool = False) -> None:
        self.module = load_module(model, sweep_module)
        self.model = model
        steps = [ph.steps for ph in model.phases]
        self.offs = np.concatenate([[0], np.cumsum(steps)]).astype(np.int64)
        K, P, n, m = int(self.offs[-1]), len(steps), model.n, model.m
        self.nth = P if durations else 0
        na = n + self.nth
        self.A = np.zeros((K, na, na))
        self.A[:, n:, n:] = np.eye(self.nth)  # dT/dt = 0
        self.B = np.zeros((K, na, m))
        self.H = np.zeros((K, na + m, na + m))
        self.gu = np.zeros((K, m))
        self.gx = np.zeros((K, na))  # the stage terms ∂H_k/∂T (0 on x)
        self.kff = np.zeros((K, m))
        self.Kfb = np.zeros((K, m, na))
        self.S0 = np.zeros((na, na))
        self.s0 = np.zeros(na)
        self.res = np.zeros(residual_offsets(model)[-1])
        self.nodes = K + P
        self.x0 = np.ascontiguousarray(model.x0, dtype=float)
        self.time_weight = float(model.symbolic.time_weight)
        self._warm()

    def _warm(self) -> None:
        """Compile (or load from numba's cache) every kernel now, at u = 0."""
        model = self.model
        U = np.zeros((int(self.offs[-1]), model.m))
        X = np.zeros((self.nodes, model.n))
        T = np.array([ph.duration for ph in model.phases], float)
        p = np.ascontiguousarray(model.p, dtype=float)
        inf = np.full(model.m, np.inf)
        with np.errstate(all="ignore"):
            self.rollout(U.copy(), X, 0.0, T, p, -inf, inf, U, X)
            self.data(U, X, T, p)
            self.riccati(U, 1.0, -inf, inf)

    def data(self, U, X, T, p):
        """Fill A, B, ∇²H and the duration terms along the nominal (U, X).

        Returns
        -------
        ndarray, shape (K, m)
            dJ/dU.  ``gx[:, n:].sum(0)`` is then dJ/dT less the time weight.
        """
        self.module.stage_data_real(X, U, p, T, self.offs, self.nth, self.A, self.B, self.H,
                                    self.gu, self.gx)
        return self.gu

    def riccati(self, U, delta, lo, hi):
        """The gains k, K with every ∇²H_k shifted by δI; (ok, d1, d2), see ``riccati``.

        Also leaves the model's value at the start, ½ δξᵀ S0 δξ + s0ᵀ δξ over
        the augmented start state ξ = (x, T), in ``S0`` and ``s0``.
        """
        return riccati(self.A, self.B, self.H, self.gu, self.gx, float(delta), U, lo, hi,
                       self.kff, self.Kfb, self.S0, self.s0)

    def rollout(self, U, X, alpha, T, p, lo, hi, U_new, X_new, dT=None) -> float:
        """J of the feedback rollout of step ``alpha``, into ``U_new`` and ``X_new``.

        ``T`` are the durations to integrate with; ``dT`` their change from the
        nominal, fed back through the gains' duration columns.
        """
        dT = np.zeros(len(T)) if dT is None else np.ascontiguousarray(dT, float)
        return self.module.rollout(self.x0, U, X, self.kff, self.Kfb, float(alpha), p,
                                   np.ascontiguousarray(T, float), dT, self.offs, lo, hi,
                                   self.time_weight, U_new, X_new, self.res)
