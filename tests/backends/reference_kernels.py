"""The complex-step reference of the stagewise kernels, which only the tests use.

``stage_data_seeded`` (and ``stage_data``, its unseeded form) give what the
method's ``stage_data_real_seeded`` of :mod:`mpdopt_cli.ddp.kernels`
gives, A_k, B_k, ∇²H_k, dJ/du_k, the duration terms and λ at the start, by
another route: each column is one complex step (ε = 1e-30) through one RK4
step (``forward_i``) and its adjoint (``backward_ws_i``), the kernels of the
sweep, so derivatives come out exact to round-off without any second
derivative of the model.  The module is generated per model beside the
method's stagewise module (it imports that module's sweep kernels and reset
kernels, and uses its horizon, :func:`~mpdopt_cli.ddp.kernels.stage_data_source`),
so only the reference itself is compiled for a test.
"""

from __future__ import annotations

from mpdopt_cli.backends.numba_backend import body_aliases, phase_bodies
from mpdopt_cli.ddp.kernels import reset_phases, stage_data_source
from mpdopt_cli.backends.tableau import RK4, ButcherTableau
from mpdopt_cli.backends.templates import render
from mpdopt_cli.cache import import_source
from mpdopt_cli.symbolic.codegen import source_hash

#: ``stage_data_i``: the stage data of phase ip from complex steps, a template
#: of :func:`mpdopt_cli.backends.templates.render` (``__I__`` the phase body).
REFERENCE = """
@njit(cache=True, error_model="numpy", inner=True)
def stage_data___I__(X, U, p, T, ts, lam, A, B, H, gu, g_aug, ip, seed):
    # X (N+1, n), U (N, m): the phase's nominal nodes and inputs; T (P,): all
    # phase durations; ts: the horizon's absolute start time; ip: the phase's index (a run-time input, so that the
    # phases sharing this body share its compiled code too).  n_dur: 0, or P when the durations are states of the
    # recursion (directions and rows ordered x, T, u).  lam (n,): the adjoint
    # just after the phase's end, before its point-cost jump; overwritten
    # with the adjoint at the phase's start.  seed (N+1, n): ∂/∂x of extra terms of J
    # at the phase's nodes (the node terms of hard constraints; zeros without),
    # added to the adjoint at each node, so gu, λ and λᵀ∇²F include them.
    N = U.shape[0]
    n = X.shape[1]
    m = U.shape[1]
    n_dur = A.shape[1] - n  # a literal of the module: its branches fold
    n_aug = n + n_dur
    eps = 1e-30
    cdt = np.complex128
    pc = p.astype(cdt)
    Tc = np.empty(T.shape[0], cdt)
    gth = np.empty(max(n_dur, 1), cdt)
    xc = np.empty(n, cdt)
    uc = np.empty((1, m), cdt)
    Xc = np.empty((2, n), cdt)
    S = np.empty((1, __STAGES__, n), cdt)
    Kc = np.empty((1, __STAGES__, n), cdt)
    Ls = np.empty((1, __STAGES__), cdt)
    lamc = np.empty(n, cdt)
    gUc = np.empty((1, m), cdt)
    Phx = np.empty(n, cdt)
    Phu = np.empty(m, cdt)
    lam_new = np.empty(n)
    # backward_ws___I__'s work arrays, allocated once for all steps
    w_pw = np.empty(p.shape[0] + n + 1, cdt)
    w_gk = np.empty(m, cdt)
    w_kbar = np.empty((__STAGES__, n), cdt)
    w_Xb = np.empty(n, cdt)
    w_lam = np.empty(n, cdt)
    for k in range(N - 1, -1, -1):
        for d in range(n_aug + m):
            for j in range(T.shape[0]):
                Tc[j] = T[j]
            for j in range(n):
                xc[j] = X[k, j]
            for r in range(m):
                uc[0, r] = U[k, r]
            if d < n:
                xc[d] += 1j * eps
            elif d < n_aug:
                Tc[d - n] += 1j * eps
            else:
                uc[0, d - n_aug] += 1j * eps
            # h = T_i / N_i, the step's start t0_i + k h, the phase's end t0_i + T_i
            t0c = ts + 0.0 * Tc[0]
            for j in range(ip):
                t0c += Tc[j]
            hc = Tc[ip] / N
            tk = t0c + k * hc
            tec = t0c + Tc[ip]
            forward___I__(xc, uc, pc, tk, hc, Xc, S, Kc, Ls)
            for j in range(n):
                col = Xc[1, j].imag / eps
                if d < n_aug:
                    A[k, j, d] = col
                else:
                    B[k, j, d - n_aug] = col
            for j in range(n):
                lamc[j] = lam[j] + seed[k + 1, j]
            for r in range(m):
                gUc[0, r] = 0.0
            eb = 0.0 * Tc[0]
            if k == N - 1:
                eb = point_grad___I__(Xc[1], uc[0], pc, tec, Phx, Phu)
                for j in range(n):
                    lamc[j] += Phx[j]
            hb, sb = backward_ws___I__(S, Kc, Ls, uc, pc, tk, hc, lamc, gUc, True, w_pw, w_gk,
                                     w_kbar, w_Xb, w_lam)
            if k == N - 1:
                for r in range(m):
                    gUc[0, r] += Phu[r]
            # ∂H_k/∂T_j through h (j = i), the step's start (j <= i) and the end time
            for j in range(n_dur):
                g = 0.0 * Tc[0]
                if j == ip:
                    g += (hb + k * sb) / N
                elif j < ip:
                    g += sb
                if j <= ip:
                    g += eb
                gth[j] = g
            for j in range(n):
                H[k, j, d] = lamc[j].imag / eps
            for j in range(n_dur):
                H[k, n + j, d] = gth[j].imag / eps
            for r in range(m):
                H[k, n_aug + r, d] = gUc[0, r].imag / eps
            if d == 0:
                for j in range(n):
                    lam_new[j] = lamc[j].real
                for r in range(m):
                    gu[k, r] = gUc[0, r].real
                for j in range(n_dur):
                    g_aug[k, n + j] = gth[j].real
        for j in range(n):
            lam[j] = lam_new[j]
    for j in range(n):  # the start node's seed (the previous phase's end: the same state)
        lam[j] += seed[0, j]
"""


def reference_source(i: int, n: int, m: int, n_dur: int, tableau: ButcherTableau = RK4) -> str:
    """``REFERENCE`` rendered for body ``i`` (n, m and n_dur as literals)."""
    return render(REFERENCE, {"n": n, "m": m, "n_dur": n_dur}, I=i, **tableau.fragments())


def module_source(model, stage_module: str, n_dur: int) -> str:
    """The reference module of ``model``; ``stage_module`` names its stagewise module."""
    P = len(model.phases)
    names = [f"{f}_{i}" for i in range(P) for f in ("forward", "backward_ws", "point_grad")]
    names += [f"reset_{kind}_{i}" for i in reset_phases(model) for kind in ("adjoint", "compose")]
    header = ('"""Generated by the mpdopt tests: the complex-step reference of the stage '
              'kernels; safe to delete."""\n'
              "import numpy as np\n"
              "from mpdopt_cli.backends._numba_env import njit\n"
              f"from {stage_module} import {', '.join(names)}\n")
    bodies = phase_bodies(model)
    kernels = "".join(reference_source(j, model.n, model.m, n_dur) for j in sorted(set(bodies)))
    return (header + "\n" + kernels + "\n" + body_aliases(["stage_data"], bodies) + "\n\n"
            + stage_data_source(model, "stage_data", "stage_data") + "\n")


def reference_module(kern):
    """The reference kernels of a :class:`~mpdopt_cli.ddp.kernels.Stagewise`.

    Its functions ``stage_data`` and ``stage_data_seeded`` take the
    arguments of the stagewise module's ``stage_data_real`` and
    ``stage_data_real_seeded``.  Compiled on first call (numba's cache).
    """
    source = module_source(kern.model, kern.module.__name__, kern.n_dur)
    return import_source(f"mpdopt_ref_{source_hash(source)}", source)[0]
