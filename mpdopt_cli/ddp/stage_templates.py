"""Per-phase templates of the stagewise kernels (numba source, ``__I__`` the phase body).

Each is a valid Python module text with named placeholders, rendered by
:func:`.templates.render` (the ``*_source`` functions below):
:mod:`.kernels` renders them once per phase body of a model (the
phases with the same expressions share one, :attr:`CompiledModel.bodies`)
into its generated module; the phase's index ``ip``, which places it on the
horizon (its start time, its duration's row), is a run-time argument, and
``__I__`` names only the body's functions that the kernel calls.  They sit
beside the sweep module's phase functions (``forward_i``, ``backward_ws_i``,
``jac_i``, ``point_grad_i``) and the symbolic second derivatives
(``hess_i``, ``point_hess_i`` on their active blocks ``ACT_HESS_i``,
``ACT_POINT_HESS_i``).  The sizes n, m and n_dur (and a congruence's n_aug, nv)
become literals of the rendered source, RK4's coefficients come from
:data:`.tableau.RK4` (:meth:`~.tableau.ButcherTableau.fragments`).

``REAL``
    ``stage_real_i``: A, B, ∇²H and the duration terms of every step of
    phase ip in one real pass per step (what the method uses).
``CONGRUENCE``
    ``_congruence___NAME__``: out += D_aᵀ H D_a on the active block of the
    Hessian ``__NAME__`` (rendered once per Hessian function of a body).
``RESET``
    ``reset_adjoint_i`` and ``reset_compose_i`` through the reset that starts
    phase i.

Only compiled code calls these (the horizon's kernels of the generated
module), so they are compiled without a CPython wrapper (``inner=True``,
:func:`~mpdopt_cli.backends._numba_env.njit`).
"""

from __future__ import annotations

from ..backends.tableau import RK4, ButcherTableau
from ..backends.templates import render


def _stage_fragments(tableau: ButcherTableau) -> dict:
    """RK4's fragments and the two stage sums of ``REAL``, as placeholder values."""
    return dict(tableau.fragments(),
                DKSUM=tableau.weighted_sum("dK[{s}, j, b]"),
                KCSUM=tableau.weighted_sum("Kc[0, {s}, j]", {3: "\n" + " " * 26}))


def real_source(i: int, n: int, m: int, n_dur: int, tableau: ButcherTableau = RK4) -> str:
    """``REAL`` rendered for body ``i``."""
    return render(REAL, {"n": n, "m": m, "n_dur": n_dur}, I=i, **_stage_fragments(tableau))


def congruence_source(name: str, n_aug: int, nv: int) -> str:
    """``CONGRUENCE`` rendered for the Hessian function ``name`` (active block n_aug, nv variables)."""
    return render(CONGRUENCE, {"n_aug": n_aug, "nv": nv}, NAME=name, UPPER=name.upper())


def reset_source(i: int, n: int, m: int, n_dur: int) -> str:
    """``RESET`` rendered for the reset that starts phase ``i`` (> 0)."""
    return render(RESET, {"n": n, "m": m, "n_dur": n_dur}, I=i, IP=i - 1)


REAL = """
@njit(cache=True, error_model="numpy", inner=True)
def stage_real___I__(X, U, p, T, ts, lam, A, B, H, gu, g_aug, ip, seed):
    # The stage data of phase ip in real arithmetic, from the symbolic second derivatives.
    # Variables v = (x, T, u) (T only when n_dur = P), node inputs q = (z, u, t).
    # Per step: the RK4 stages forward with their Jacobians, carried as
    # tangents D_s = dq_s/dv; the step's adjoint back (backward___I__'s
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
    n_dur = A.shape[1] - n  # a literal of the module: its branches fold
    n_aug = n + n_dur
    nv = n_aug + m
    nq = n + m + 1
    npar = p.shape[0]
    t0 = ts
    for j in range(ip):
        t0 += T[j]
    h = T[ip] / N
    te = t0 + T[ip]
    uc = np.empty((1, m))
    Xs = np.empty((2, n))
    S = np.empty((1, __STAGES__, n))
    Kc = np.empty((1, __STAGES__, n))
    Ls = np.empty((1, __STAGES__))
    lamc = np.empty(n)
    Phx = np.empty(n)
    Phu = np.empty(m)
    fx = np.empty((__STAGES__, n, n))
    fu = np.empty((__STAGES__, n, m))
    ft = np.empty((__STAGES__, n))
    Lx = np.empty((__STAGES__, n))
    Lu = np.empty((__STAGES__, m))
    Lt = np.empty(__STAGES__)
    kbar = np.empty((__STAGES__, n))
    Xb = np.empty((__STAGES__, n))
    gk = np.empty(m)
    dK = np.empty((__STAGES__, n, nv))
    Ds = np.zeros((__STAGES__, nq, nv))
    DF = np.zeros((nq, nv))
    for r in range(m):
        DF[n + r, n_aug + r] = 1.0
        for s in range(__STAGES__):
            Ds[s, n + r, n_aug + r] = 1.0
    if n_dur > 0:  # the end time t0 + T_i
        for j in range(ip + 1):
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
        forward___I__(X[k], uc, p, tk, h, Xs, S, Kc, Ls)
        for s in range(__STAGES__):
            c = __C__
            D = Ds[s]
            for j in range(n):  # dz_s = dx + c (h dk_(s-1) + k_(s-1) dh)
                for b in range(nv):
                    D[j, b] = 1.0 if b == j else 0.0
                    if s > 0:
                        D[j, b] += c * h * dK[s - 1, j, b]
                if s > 0 and n_dur > 0:
                    D[j, n + ip] += c * Kc[0, s - 1, j] / N
            if n_dur > 0:  # t_s = t0 + (k + c) h
                for j in range(ip):
                    D[n + m, n + j] = 1.0
                D[n + m, n + ip] = (k + c) / N
            Lt[s] = jac___I__(S[0, s], u, p, tk + c * h, fx[s], fu[s], ft[s], Lx[s], Lu[s])
            for j in range(n):
                for b in range(nv):
                    acc = ft[s, j] * D[n + m, b]
                    for r in range(n):
                        acc += fx[s, j, r] * D[r, b]
                    if b >= n_aug:
                        acc += fu[s, j, b - n_aug]
                    dK[s, j, b] = acc
        # dF = [I 0 0] + h/6 Σ w_s dk_s + (1/6) Σ w_s k_s dh: the step's A and B
        for j in range(n):
            for b in range(nv):
                v = (1.0 if b == j else 0.0) + h / __DEN__ * (
                    __DKSUM__)
                if n_dur > 0 and b == n + ip:
                    v += (__KCSUM__) / (__DEN__ * N)
                DF[j, b] = v
                if b < n_aug:
                    A[k, j, b] = v
                else:
                    B[k, j, b - n_aug] = v
        for j in range(n):
            lamc[j] = lam[j] + seed[k + 1, j]
        for r in range(m):
            gk[r] = 0.0
        eb = 0.0
        if k == N - 1:
            eb = point_grad___I__(Xs[1], u, p, te, Phx, Phu)
            for j in range(n):
                lamc[j] += Phx[j]
            for r in range(m):
                gk[r] = Phu[r]
        # the adjoint of the step (backward___I__); lamc is λ' = ∂/∂F
        hbar = 0.0
        sbar = 0.0
        for s in range(__STAGES__):
            w = __W__
            acc = Ls[0, s]
            for j in range(n):
                acc += Kc[0, s, j] * lamc[j]
                kbar[s, j] = w / __DEN__ * h * lamc[j]
            hbar += w / __DEN__ * acc
        for j in range(n):
            lam[j] = lamc[j]
        for s in range(__LAST__, -1, -1):
            w = __W__
            c = __C__
            lb = w / __DEN__ * h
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
                a = __A__
                for j in range(n):
                    kbar[s - 1, j] += a * h * Xb[s, j]
                    hbar += a * Kc[0, s - 1, j] * Xb[s, j]
        # ∂H_k/∂T_j through h (j = i), the step's start (j < i) and the end time
        for j in range(n_dur):
            g = 0.0
            if j == ip:
                g += (hbar + k * sbar) / N
            elif j < ip:
                g += sbar
            if j <= ip:
                g += eb
            g_aug[k, n + j] = g
        for a in range(nv):
            for b in range(nv):
                Hk[a, b] = 0.0
        for s in range(__STAGES__):
            c = __C__
            w = __W__
            for j in range(n):
                pw[npar + j] = kbar[s, j]
            pw[npar + n] = w / __DEN__ * h
            if ACT_HESS___I__.shape[0] > 0:
                hess___I__(S[0, s], u, pw, tk + c * h, Hs)
                _congruence_hess___I__(Hs, Ds[s], HD, Hk)
        if k == N - 1 and ACT_POINT_HESS___I__.shape[0] > 0:
            point_hess___I__(Xs[1], u, p, te, Hs)
            _congruence_point_hess___I__(Hs, DF, HD, Hk)
        if n_dur > 0:
            # the products with h: tv = Σ_s>0 c_s z̄_sᵀdk_(s-1) + Σ_s w_s/6 (λ'ᵀdk_s + dL_s)
            for b in range(nv):
                acc = 0.0
                for s in range(__STAGES__):
                    c = __C__
                    w = __W__
                    dl = Lt[s] * Ds[s, n + m, b]
                    if b >= n_aug:
                        dl += Lu[s, b - n_aug]
                    for j in range(n):
                        dl += Lx[s, j] * Ds[s, j, b] + lamc[j] * dK[s, j, b]
                        if s > 0:
                            acc += c * Xb[s, j] * dK[s - 1, j, b]
                    acc += w / __DEN__ * dl
                tv[b] = acc / N
            ci = n + ip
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
    for j in range(n):  # the start node's seed (the previous phase's end: the same state)
        lam[j] += seed[0, j]
"""

CONGRUENCE = """
@njit(cache=True, error_model="numpy", inner=True)
def _congruence___NAME__(Hs, D, HD, out):
    # The upper triangle of out (nv, nv) += D_aᵀ Hs D_a, where Hs (n_aug, n_aug) is
    # __NAME__'s Hessian on its active block, act (n_aug,) the block's rows of
    # D (nq, nv) and D_a = D[act]; zero entries skipped (tangents are sparse
    # too).  HD (>= n_aug, nv) is work space.  The block and the sizes are
    # literals (the loops unroll).
    act = ACT___UPPER__
    n_aug = act.shape[0]
    nv = D.shape[1]
    for a in range(n_aug):
        for b in range(nv):
            HD[a, b] = 0.0
        for r in range(n_aug):
            hv = Hs[a, r]
            if hv != 0.0:
                row = act[r]
                for b in range(nv):
                    HD[a, b] += hv * D[row, b]
    for r in range(n_aug):
        row = act[r]
        for a in range(nv):
            dv = D[row, a]
            if dv != 0.0:
                for b in range(a, nv):
                    out[a, b] += dv * HD[r, b]
"""

# Through a reset x⁺ = R(x⁻, t_s) at the start of phase i (rendered once per
# phase with a reset; ip = i - 1, the phase that the reset ends).  The
# horizon's kernels call ``reset_adjoint_i`` after phase i's stage kernel
# (λ⁻ = R_xᵀλ⁺ enters phase ip's step Hamiltonians, so their λᵀ∇²F is that of
# λ⁺ᵀR∘F) and ``reset_compose_i`` after phase ip's, on its last step k.
RESET = """
@njit(cache=True, error_model="numpy", inner=True)
def reset_adjoint___I__(xm, u, p, tsw, lam, R, Rx, Rt, lamp):
    # R, R_x, R_t at (x⁻, t_s) into R, Rx, Rt; λ⁺ kept in lamp, lam ← R_xᵀλ⁺.
    n = xm.shape[0]
    reset___I__(xm, u, p, tsw, R, Rx, Rt)
    for j in range(n):
        lamp[j] = lam[j]
    for j in range(n):
        acc = 0.0
        for r in range(n):
            acc += Rx[r, j] * lamp[r]
        lam[j] = acc
    return 0.0


@njit(cache=True, error_model="numpy", inner=True)
def reset_compose___I__(xm, u, p, tsw, k, A, B, H, g_aug, Rx, Rt, lamp, Apre, Bpre):
    # Step k ends phase __IP__: its map becomes x⁺ = R(F_k(x, T, u), t_s(T)).
    # A_k, B_k ← R_x [A_k B_k] (+ R_t on the duration columns of T_0..T___IP__,
    # which t_s = ts + Σ_(j<=__IP__) T_j moves); ∂H_k/∂T_j gains λ⁺ᵀR_t; ∇²H_k
    # gains D_Fᵀ ∇²_q(λ⁺ᵀR) D_F with D_F = ∂(x⁻, u, t_s)/∂(x, T, u), the
    # step's own tangents before the reset (kept in Apre, Bpre for the node
    # terms at x⁻).
    n = xm.shape[0]
    m = u.shape[0]
    n_dur = A.shape[1] - n
    n_aug = n + n_dur
    nv = n_aug + m
    nq = n + m + 1
    npar = p.shape[0]
    for j in range(n_aug):
        for b in range(n_aug):
            Apre[j, b] = A[k, j, b]
        for b in range(m):
            Bpre[j, b] = B[k, j, b]
    for j in range(n):
        for b in range(n_aug):
            acc = 0.0
            for r in range(n):
                acc += Rx[j, r] * Apre[r, b]
            A[k, j, b] = acc
        for b in range(m):
            acc = 0.0
            for r in range(n):
                acc += Rx[j, r] * Bpre[r, b]
            B[k, j, b] = acc
    if n_dur > 0:
        g = 0.0
        for j in range(n):
            g += Rt[j] * lamp[j]
        for jt in range(__IP__ + 1):
            for j in range(n):
                A[k, j, n + jt] += Rt[j]
            g_aug[k, n + jt] += g
    if ACT_RESET_HESS___I__.shape[0] > 0:
        pw = np.empty(npar + n)
        for j in range(npar):
            pw[j] = p[j]
        for j in range(n):
            pw[npar + j] = lamp[j]
        Hs = np.empty((nq, nq))
        reset_hess___I__(xm, u, pw, tsw, Hs)
        D = np.zeros((nq, nv))
        for j in range(n):
            for b in range(n_aug):
                D[j, b] = Apre[j, b]
            for b in range(m):
                D[j, n_aug + b] = Bpre[j, b]
        for r in range(m):
            D[n + r, n_aug + r] = 1.0
        if n_dur > 0:
            for jt in range(__IP__ + 1):
                D[n + m, n + jt] = 1.0
        HD = np.empty((nq, nv))
        Hk = np.zeros((nv, nv))
        _congruence_reset_hess___I__(Hs, D, HD, Hk)
        for a in range(nv):
            H[k, a, a] += Hk[a, a]
            for b in range(a + 1, nv):
                H[k, a, b] += Hk[a, b]
                H[k, b, a] += Hk[a, b]
    return 0.0
"""
