"""The tape interpreter and the RK4 sweeps over it, compiled once per installation.

Every function here is part of the package and compiled by numba with
``cache=True`` (:mod:`._numba_env`): the first solve after installing mpdopt
compiles them (per dtype: float64, and complex128 for complex-step products),
every later model only loads them.  A model enters as data, the
:class:`~mpdopt_cli.symbolic.tape.Program` of its phases, and sizes (n, m,
the phase count and step counts) are run-time values, so nothing here is
specialised to a model.

The sweeps do, step by step, what :mod:`.numpy_backend` does (see its
docstring for the equations): RK4 forward with its stage tape, the point
terms, the resets, and the discrete adjoint in which each stage's adjoint
is the vector-Jacobian product tape ``vjp`` of wᵀf + c L (w = k̄_s,
c = l̄_s passed after p), as in the generated kernels of
:mod:`.numba_backend`.  The buffer layout is that backend's (nodes of phase
i at rows offs[i] + i .. offs[i + 1] + i of X).
"""

from __future__ import annotations

import numpy as np

from ..symbolic.tape import (ABS, ACOS, ADD, ASIN, ATAN, ATAN2, COS, COSH, DIV, EXP, LC, LOG,
                             LP, LT, LU, LX, MUL, NEG, POWF, POWI, SIGN, SIN, SINH, SQRT, ST,
                             SUB, TAN, TANH)
from ._numba_env import njit
from .tableau import RK4

#: RK4's coefficients (:data:`.tableau.RK4`), which numba freezes into the
#: compiled code as constants: stage s reads x + A[s] h k_(s-1) at t + C[s] h,
#: the step is x + h/D Σ W[s] k_s.
_A, _C, _W, _D = RK4.coupling, RK4.nodes, RK4.weights, RK4.denominator
_STAGES = RK4.stages

#: Index of each function in a program's table (symbolic.tape.KINDS).
RHS, VJP, POINT, POINT_GRAD, RESET = 0, 1, 2, 3, 4


@njit(cache=True, error_model="numpy")
def run(code, start, stop, consts, x, u, p, t, reg, out, iu, lay):
    """Run instructions [start, stop) of ``code`` on (x, u, p, t) into ``out``.

    ``reg`` holds the registers, of the dtype of the arithmetic (float64 or
    complex128, as ``out``); ``iu`` is the imaginary unit of that dtype
    (0.0 for float64, 1j for complex128), which the complex-step form of
    atan2 needs (numpy's arctan2 takes no complex numbers).  The inputs are
    written to their registers first, from lay = (first register of x, u,
    p, t) (:func:`~mpdopt_cli.symbolic.tape.resolve`); code with load
    instructions reads them from the arguments instead.
    """
    for j in range(x.shape[0]):
        reg[lay[0] + j] = x[j]
    for j in range(u.shape[0]):
        reg[lay[1] + j] = u[j]
    for j in range(p.shape[0]):
        reg[lay[2] + j] = p[j]
    reg[lay[3]] = t
    for k in range(out.shape[0]):
        out[k] = 0.0
    for k in range(start, stop):
        op = code[k, 0]
        d = code[k, 1]
        a = code[k, 2]
        # the frequent instructions first: each is one comparison further
        if op == MUL:
            reg[d] = reg[a] * reg[code[k, 3]]
        elif op == ADD:
            reg[d] = reg[a] + reg[code[k, 3]]
        elif op == LC:
            reg[d] = consts[a]
        elif op == SUB:
            reg[d] = reg[a] - reg[code[k, 3]]
        elif op == LX:
            reg[d] = x[a]
        elif op == ST:
            out[d] = reg[a]
        elif op == LP:
            reg[d] = p[a]
        elif op == LU:
            reg[d] = u[a]
        elif op == LT:
            reg[d] = t
        elif op == DIV:
            reg[d] = reg[a] / reg[code[k, 3]]
        elif op == NEG:
            reg[d] = -reg[a]
        elif op == POWI:
            r = reg[a]
            acc = r
            for _ in range(code[k, 3] - 1):
                acc = acc * r
            reg[d] = acc
        elif op == SIN:
            reg[d] = np.sin(reg[a])
        elif op == COS:
            reg[d] = np.cos(reg[a])
        elif op == SQRT:
            reg[d] = np.sqrt(reg[a])
        elif op == EXP:
            reg[d] = np.exp(reg[a])
        elif op == TANH:
            reg[d] = np.tanh(reg[a])
        elif op == SIGN:
            reg[d] = np.sign(reg[a].real)
        elif op == ABS:
            reg[d] = np.sign(reg[a].real) * reg[a]
        elif op == TAN:
            reg[d] = np.tan(reg[a])
        elif op == LOG:
            reg[d] = np.log(reg[a])
        elif op == SINH:
            reg[d] = np.sinh(reg[a])
        elif op == COSH:
            reg[d] = np.cosh(reg[a])
        elif op == ASIN:
            reg[d] = np.arcsin(reg[a])
        elif op == ACOS:
            reg[d] = np.arccos(reg[a])
        elif op == ATAN:
            reg[d] = np.arctan(reg[a])
        elif op == ATAN2:
            y = reg[a]
            xx = reg[code[k, 3]]
            # value at the real parts, first-order term along the imaginary ones
            yr, xr = y.real, xx.real
            reg[d] = (np.arctan2(yr, xr)
                      + iu * (xr * y.imag - yr * xx.imag) / (xr * xr + yr * yr))
        elif op == POWF:
            reg[d] = reg[a] ** reg[code[k, 3]]


@njit(cache=True, error_model="numpy")
def forward(code, table, consts, n_reg, has_reset, lay, x0, U, p, T, ts, offs, tw, X, S, K, Ls,
            res, roffs, RO, out, iu):
    """Every phase forward, with the stage tape; the point terms; J.

    Fills X, S, K, Ls (the tape of the adjoint), ``res`` (the point
    residuals, packed by ``roffs``), RO[i] (phase i's reset output R, R_x,
    R_t), out[:P] (running cost) and out[P:2P] (Φ_i).  J is NaN when the
    last node is not finite (RK4 never makes a non-finite state finite
    again).
    """
    P = T.shape[0]
    n = X.shape[1]
    dt = X.dtype
    reg = np.empty(n_reg, dt)
    for j in range(consts.shape[0]):
        reg[j] = consts[j]
    fo = np.empty(n + 1, dt)
    xs = np.empty(n, dt)
    zero = 0.0 * T[0]
    J = tw * zero
    t0 = ts + zero
    for i in range(P):
        a, b = offs[i], offs[i + 1]
        N = b - a
        h = T[i] / N
        row = a + i
        if i == 0:
            for j in range(n):
                X[row, j] = x0[j]
        else:
            for j in range(n):
                X[row, j] = X[row - 1, j]
            if has_reset[i]:
                run(code, table[i, RESET, 0], table[i, RESET, 1], consts, X[row - 1], U[a], p,
                    t0, reg, RO[i], iu, lay)
                for j in range(n):
                    X[row, j] = RO[i, j]
        q = zero
        for k in range(N):
            t = t0 + k * h
            u = U[a + k]
            r = row + k
            for s in range(_STAGES):
                if s == 0:
                    for j in range(n):
                        S[a + k, 0, j] = X[r, j]
                else:
                    c = _A[s]
                    for j in range(n):
                        S[a + k, s, j] = X[r, j] + c * h * K[a + k, s - 1, j]
                c = _C[s]
                for j in range(n):
                    xs[j] = S[a + k, s, j]
                run(code, table[i, RHS, 0], table[i, RHS, 1], consts, xs, u, p, t + c * h,
                    reg, fo, iu, lay)
                for j in range(n):
                    K[a + k, s, j] = fo[j]
                Ls[a + k, s] = fo[n]
            for j in range(n):
                X[r + 1, j] = X[r, j] + h / _D * (_W[0] * K[a + k, 0, j] + _W[1] * K[a + k, 1, j]
                                                  + _W[2] * K[a + k, 2, j] + _W[3] * K[a + k, 3, j])
            q += h / _D * (_W[0] * Ls[a + k, 0] + _W[1] * Ls[a + k, 1] + _W[2] * Ls[a + k, 2]
                           + _W[3] * Ls[a + k, 3])
        te = t0 + T[i]
        po = np.empty(1 + roffs[i + 1] - roffs[i], dt)
        run(code, table[i, POINT, 0], table[i, POINT, 1], consts, X[b + i], U[b - 1], p, te,
            reg, po, iu, lay)
        for j in range(roffs[i + 1] - roffs[i]):
            res[roffs[i] + j] = po[1 + j]
        out[i] = q
        out[P + i] = po[0]
        J += q + po[0] + tw * T[i]
        t0 = te
    for j in range(n):
        J += 0.0 * X[offs[P] + P - 1, j]
    return J


@njit(cache=True, error_model="numpy")
def backward(code, table, consts, n_reg, has_reset, lay, U, p, T, ts, offs, tw, X, S, K, Ls, RO,
             gU, out, seeded, seed, tseed, iu):
    """The adjoint of :func:`forward`: dJ/dU into gU, dJ/dT into out[2P:3P].

    ``seed`` (the layout of X) holds node-term seeds ∂c/∂x_k when
    ``seeded``, added to λ_k as the sweep reaches node k; ``tseed`` (2, P)
    then holds the node times' adjoints of each phase's step and start
    (:func:`~mpdopt_cli.backends.base.node_time_adjoints`).  Returns λ at
    the start state.
    """
    P = T.shape[0]
    n = X.shape[1]
    m = U.shape[1]
    npar = p.shape[0]
    dt = X.dtype
    reg = np.empty(n_reg, dt)
    for j in range(consts.shape[0]):
        reg[j] = consts[j]
    pw = np.empty(npar + n + 1, dt)
    for j in range(npar):
        pw[j] = p[j]
    vo = np.empty(n + m + 1, dt)
    lam = np.zeros(n, dt)
    lam_new = np.empty(n, dt)
    kbar = np.empty((_STAGES, n), dt)
    xs = np.empty(n, dt)
    zero = 0.0 * T[0]
    # start times of every phase
    starts = np.empty(P + 1, dt)
    starts[0] = ts + zero
    for i in range(P):
        starts[i + 1] = starts[i] + T[i]
    after = zero
    for i in range(P - 1, -1, -1):
        a, b = offs[i], offs[i + 1]
        N = b - a
        h = T[i] / N
        t0 = starts[i]
        row = a + i
        run(code, table[i, POINT_GRAD, 0], table[i, POINT_GRAD, 1], consts, X[b + i], U[b - 1],
            p, starts[i + 1], reg, vo, iu, lay)
        for j in range(n):
            lam[j] += vo[j]
        phu = vo[n:n + m].copy()
        eb = vo[n + m]
        hbar = zero
        sbar = zero
        for k in range(N - 1, -1, -1):
            u = U[a + k]
            if seeded:
                for j in range(n):
                    lam[j] += seed[row + k + 1, j]
            for s in range(_STAGES):
                w = _W[s]
                for j in range(n):
                    kbar[s, j] = w / _D * h * lam[j]
                acc = Ls[a + k, s]
                for j in range(n):
                    acc += K[a + k, s, j] * lam[j]
                hbar += w / _D * acc
            for j in range(n):
                lam_new[j] = lam[j]
            for r in range(m):
                gU[a + k, r] = zero
            for s in range(_STAGES - 1, -1, -1):
                w = _W[s]
                c = _C[s]
                for j in range(n):
                    pw[npar + j] = kbar[s, j]
                    xs[j] = S[a + k, s, j]
                pw[npar + n] = w / _D * h
                run(code, table[i, VJP, 0], table[i, VJP, 1], consts, xs, u, pw,
                    t0 + (k + c) * h, reg, vo, iu, lay)
                for r in range(m):
                    gU[a + k, r] += vo[n + r]
                for j in range(n):
                    lam_new[j] += vo[j]
                tb = vo[n + m]
                sbar += tb
                hbar += (k + c) * tb
                if s > 0:
                    c2 = _A[s]
                    for j in range(n):
                        kbar[s - 1, j] += c2 * h * vo[j]
                        hbar += c2 * K[a + k, s - 1, j] * vo[j]
            for j in range(n):
                lam[j] = lam_new[j]
        if seeded:
            for j in range(n):
                lam[j] += seed[row, j]
            hbar += tseed[0, i]
            sbar += tseed[1, i]
        for r in range(m):
            gU[b - 1, r] += phu[r]
        out[2 * P + i] = hbar / N + eb + after + tw
        if i > 0 and has_reset[i]:
            # through x_start = R(x⁻, t_s): R_t on the start time, R_xᵀ on λ
            for j in range(n):
                sbar += RO[i, n + n * n + j] * lam[j]
            for j in range(n):
                acc = zero
                for r in range(n):
                    acc += RO[i, n + r * n + j] * lam[r]
                lam_new[j] = acc
            for j in range(n):
                lam[j] = lam_new[j]
        after += sbar + eb
    return lam


# ---------------------------------------------------------------------------
# The stage kernels of the ddp method over a stagewise program
# (symbolic.tape.stage_program): the templates of mpdopt_cli.ddp.stage_templates and the
# horizon loops of mpdopt_cli.ddp.kernels with every call of a generated function
# replaced by its tape, and the sizes (n, m, n_dur) run-time values.  The
# arithmetic is theirs, operation for operation (no reassociation without
# fastmath), so the stage data and the rollout are those of the specialised
# kernels bit for bit (tests/backends/test_tape_ddp.py).

#: Index of each function in a stagewise program's table (symbolic.tape.STAGE_KINDS).
S_RHS, S_JAC, S_POINT, S_POINT_GRAD, S_HESS, S_POINT_HESS, S_RESET, S_RESET_HESS = range(8)


@njit(cache=True, error_model="numpy")
def congruence(Hs, act, n_aug, D, HD, out, nv):
    """The upper triangle of out (nv, nv) += D_aᵀ Hs D_a (``_congruence_*``'s arithmetic).

    Hs: the Hessian on its active block, flat (n_aug * n_aug, row-major, as the
    tape stores it); act: the block's rows of D (nq, nv); HD (>= n_aug, nv)
    work space; zero entries skipped.
    """
    for a in range(n_aug):
        for b in range(nv):
            HD[a, b] = 0.0
        for r in range(n_aug):
            hv = Hs[a * n_aug + r]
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


@njit(cache=True, error_model="numpy")
def stage_real(code, table, consts, lay, act, nact, reg, X, U, p, T, ts, lam, A, B, H, gu, g_aug,
               ip, seed, n_dur):
    """``stage_real_{i}`` of :data:`mpdopt_cli.ddp.stage_templates.REAL` for phase ``ip`` on the tape.

    ``reg``: the registers, constants written; ``act``, ``nact``: the
    program's active blocks.  See the template for the equations.
    """
    N = U.shape[0]
    n = X.shape[1]
    m = U.shape[1]
    n_aug = n + n_dur
    nv = n_aug + m
    nq = n + m + 1
    npar = p.shape[0]
    t0 = ts
    for j in range(ip):
        t0 += T[j]
    h = T[ip] / N
    te = t0 + T[ip]
    u = np.empty(m)
    Xs = np.empty((2, n))
    S = np.empty((_STAGES, n))
    Kc = np.empty((_STAGES, n))
    Ls = np.empty(_STAGES)
    lamc = np.empty(n)
    fo = np.empty(n + 1)
    nj = n * n + n * m + 2 * n + m + 1
    jo = np.empty(nj)
    po = np.empty(n + m + 1)
    fx = np.empty((_STAGES, n, n))
    fu = np.empty((_STAGES, n, m))
    ft = np.empty((_STAGES, n))
    Lx = np.empty((_STAGES, n))
    Lu = np.empty((_STAGES, m))
    Lt = np.empty(_STAGES)
    kbar = np.empty((_STAGES, n))
    Xb = np.empty((_STAGES, n))
    gk = np.empty(m)
    dK = np.empty((_STAGES, n, nv))
    Ds = np.zeros((_STAGES, nq, nv))
    DF = np.zeros((nq, nv))
    for r in range(m):
        DF[n + r, n_aug + r] = 1.0
        for s in range(_STAGES):
            Ds[s, n + r, n_aug + r] = 1.0
    if n_dur > 0:  # the end time t0 + T_i
        for j in range(ip + 1):
            DF[n + m, n + j] = 1.0
    tv = np.empty(nv)
    pw = np.empty(npar + n + 1)
    for j in range(npar):
        pw[j] = p[j]
    na_h = nact[ip, 0]
    na_p = nact[ip, 1]
    Hs = np.empty(max(na_h * na_h, na_p * na_p, 1))
    HD = np.empty((nq, nv))
    Hk = np.empty((nv, nv))
    for k in range(N - 1, -1, -1):
        for r in range(m):
            u[r] = U[k, r]
        tk = t0 + k * h
        # forward_{i} over this one step (its start time t0 + 0 h)
        for j in range(n):
            Xs[0, j] = X[k, j]
        t = tk + 0 * h
        for s in range(_STAGES):
            if s == 0:
                for j in range(n):
                    S[0, j] = Xs[0, j]
            else:
                a = _A[s]
                for j in range(n):
                    S[s, j] = Xs[0, j] + a * h * Kc[s - 1, j]
            c = _C[s]
            run(code, table[ip, S_RHS, 0], table[ip, S_RHS, 1], consts, S[s], u, p, t + c * h,
                reg, fo, 0.0, lay)
            for j in range(n):
                Kc[s, j] = fo[j]
            Ls[s] = fo[n]
        for j in range(n):
            Xs[1, j] = Xs[0, j] + h / _D * (_W[0] * Kc[0, j] + _W[1] * Kc[1, j]
                                            + _W[2] * Kc[2, j] + _W[3] * Kc[3, j])
        for s in range(_STAGES):
            c = _C[s]
            D = Ds[s]
            for j in range(n):  # dz_s = dx + c (h dk_(s-1) + k_(s-1) dh)
                for b in range(nv):
                    D[j, b] = 1.0 if b == j else 0.0
                    if s > 0:
                        D[j, b] += c * h * dK[s - 1, j, b]
                if s > 0 and n_dur > 0:
                    D[j, n + ip] += c * Kc[s - 1, j] / N
            if n_dur > 0:  # t_s = t0 + (k + c) h
                for j in range(ip):
                    D[n + m, n + j] = 1.0
                D[n + m, n + ip] = (k + c) / N
            run(code, table[ip, S_JAC, 0], table[ip, S_JAC, 1], consts, S[s], u, p,
                tk + c * h, reg, jo, 0.0, lay)
            o = 0
            for j in range(n):
                for r in range(n):
                    fx[s, j, r] = jo[o]
                    o += 1
            for j in range(n):
                for r in range(m):
                    fu[s, j, r] = jo[o]
                    o += 1
            for j in range(n):
                ft[s, j] = jo[o + j]
                Lx[s, j] = jo[o + n + j]
            for r in range(m):
                Lu[s, r] = jo[o + 2 * n + r]
            Lt[s] = jo[nj - 1]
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
                v = (1.0 if b == j else 0.0) + h / _D * (
                    _W[0] * dK[0, j, b] + _W[1] * dK[1, j, b] + _W[2] * dK[2, j, b]
                    + _W[3] * dK[3, j, b])
                if n_dur > 0 and b == n + ip:
                    v += (_W[0] * Kc[0, j] + _W[1] * Kc[1, j] + _W[2] * Kc[2, j]
                          + _W[3] * Kc[3, j]) / (_D * N)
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
            run(code, table[ip, S_POINT_GRAD, 0], table[ip, S_POINT_GRAD, 1], consts, Xs[1], u,
                p, te, reg, po, 0.0, lay)
            eb = po[n + m]
            for j in range(n):
                lamc[j] += po[j]
            for r in range(m):
                gk[r] = po[n + r]
        # the adjoint of the step (backward_{i}); lamc is λ' = ∂/∂F
        hbar = 0.0
        sbar = 0.0
        for s in range(_STAGES):
            w = _W[s]
            acc = Ls[s]
            for j in range(n):
                acc += Kc[s, j] * lamc[j]
                kbar[s, j] = w / _D * h * lamc[j]
            hbar += w / _D * acc
        for j in range(n):
            lam[j] = lamc[j]
        for s in range(_STAGES - 1, -1, -1):
            w = _W[s]
            c = _C[s]
            lb = w / _D * h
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
                a = _A[s]
                for j in range(n):
                    kbar[s - 1, j] += a * h * Xb[s, j]
                    hbar += a * Kc[s - 1, j] * Xb[s, j]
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
        for s in range(_STAGES):
            c = _C[s]
            w = _W[s]
            for j in range(n):
                pw[npar + j] = kbar[s, j]
            pw[npar + n] = w / _D * h
            if na_h > 0:
                run(code, table[ip, S_HESS, 0], table[ip, S_HESS, 1], consts, S[s], u, pw,
                    tk + c * h, reg, Hs[:na_h * na_h], 0.0, lay)
                congruence(Hs, act[ip, 0], na_h, Ds[s], HD, Hk, nv)
        if k == N - 1 and na_p > 0:
            run(code, table[ip, S_POINT_HESS, 0], table[ip, S_POINT_HESS, 1], consts, Xs[1], u,
                p, te, reg, Hs[:na_p * na_p], 0.0, lay)
            congruence(Hs, act[ip, 1], na_p, DF, HD, Hk, nv)
        if n_dur > 0:
            # the products with h: tv = Σ_s>0 c_s z̄_sᵀdk_(s-1) + Σ_s w_s/6 (λ'ᵀdk_s + dL_s)
            for b in range(nv):
                acc = 0.0
                for s in range(_STAGES):
                    c = _C[s]
                    w = _W[s]
                    dl = Lt[s] * Ds[s, n + m, b]
                    if b >= n_aug:
                        dl += Lu[s, b - n_aug]
                    for j in range(n):
                        dl += Lx[s, j] * Ds[s, j, b] + lamc[j] * dK[s, j, b]
                        if s > 0:
                            acc += c * Xb[s, j] * dK[s - 1, j, b]
                    acc += w / _D * dl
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


@njit(cache=True, error_model="numpy")
def _reset_out(code, table, consts, lay, reg, i, xm, u, p, tsw, ro, R, Rx, Rt):
    """R, R_x, R_t of phase i's reset at (x⁻, t_s) (``reset_{i}``), via its tape into ro."""
    n = R.shape[0]
    run(code, table[i, S_RESET, 0], table[i, S_RESET, 1], consts, xm, u, p, tsw, reg, ro, 0.0,
        lay)
    for j in range(n):
        R[j] = ro[j]
        Rt[j] = ro[n + n * n + j]
        for r in range(n):
            Rx[j, r] = ro[n + j * n + r]


@njit(cache=True, error_model="numpy")
def reset_compose(code, table, consts, lay, act, nact, reg, i, xm, u, p, tsw, k, A, B, H, g_aug,
                  Rx, Rt, lamp, Apre, Bpre, n_dur):
    """``reset_compose_{i}`` of :data:`mpdopt_cli.ddp.stage_templates.RESET` on the tape (phase i's reset)."""
    n = Rx.shape[0]
    m = B.shape[2]
    n_aug = n + n_dur
    nv = n_aug + m
    nq = n + m + 1
    npar = p.shape[0]
    ip = i - 1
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
        for jt in range(ip + 1):
            for j in range(n):
                A[k, j, n + jt] += Rt[j]
            g_aug[k, n + jt] += g
    na_r = nact[i, 2]
    if na_r > 0:
        pw = np.empty(npar + n)
        for j in range(npar):
            pw[j] = p[j]
        for j in range(n):
            pw[npar + j] = lamp[j]
        Hs = np.empty(na_r * na_r)
        run(code, table[i, S_RESET_HESS, 0], table[i, S_RESET_HESS, 1], consts, xm, u, pw, tsw,
            reg, Hs, 0.0, lay)
        D = np.zeros((nq, nv))
        for j in range(n):
            for b in range(n_aug):
                D[j, b] = Apre[j, b]
            for b in range(m):
                D[j, n_aug + b] = Bpre[j, b]
        for r in range(m):
            D[n + r, n_aug + r] = 1.0
        if n_dur > 0:
            for jt in range(ip + 1):
                D[n + m, n + jt] = 1.0
        HD = np.empty((nq, nv))
        Hk = np.zeros((nv, nv))
        congruence(Hs, act[i, 2], na_r, D, HD, Hk, nv)
        for a in range(nv):
            H[k, a, a] += Hk[a, a]
            for b in range(a + 1, nv):
                H[k, a, b] += Hk[a, b]
                H[k, b, a] += Hk[a, b]


@njit(cache=True, error_model="numpy")
def stage_data(code, table, consts, n_reg, has_reset, lay, act, nact, X, U, p, T, offs, A, B, H,
               gu, g_aug, ts, seed, n_dur, Apre, Bpre):
    """``stage_data_real_seeded`` of :mod:`mpdopt_cli.ddp.kernels` on the tape: every phase backwards.

    ``Apre``, ``Bpre`` (P, n_aug, n_aug) and (P, n_aug, m): the steps before a
    reset (any arrays of that rank where no phase has one).  Returns λ at
    the start.
    """
    P = T.shape[0]
    n = X.shape[1]
    reg = np.empty(n_reg)
    for j in range(consts.shape[0]):
        reg[j] = consts[j]
    lam = np.zeros(n)
    R = np.empty(n)
    Rx = np.empty((n, n))
    Rt = np.empty(n)
    lamp = np.empty(n)
    ro = np.empty(2 * n + n * n)
    for i in range(P - 1, -1, -1):
        a, b = offs[i], offs[i + 1]
        stage_real(code, table, consts, lay, act, nact, reg, X[a + i:b + i + 1], U[a:b], p, T,
                   ts, lam, A[a:b], B[a:b], H[a:b], gu[a:b], g_aug[a:b], i,
                   seed[a + i:b + i + 1], n_dur)
        if i + 1 < P and has_reset[i + 1]:  # phase i's last step maps through the reset
            tsw = ts
            for j in range(i + 1):
                tsw += T[j]
            _reset_out(code, table, consts, lay, reg, i + 1, X[b + i], U[b], p, tsw, ro, R,
                       Rx, Rt)
            reset_compose(code, table, consts, lay, act, nact, reg, i + 1, X[b + i], U[b], p,
                          tsw, b - 1, A, B, H, g_aug, Rx, Rt, lamp, Apre[i], Bpre[i], n_dur)
        if i > 0 and has_reset[i]:  # reset_adjoint_{i}: λ⁺ kept, λ ← R_xᵀλ⁺
            tsw = ts
            for j in range(i):
                tsw += T[j]
            _reset_out(code, table, consts, lay, reg, i, X[a + i - 1], U[a], p, tsw, ro, R, Rx,
                       Rt)
            for j in range(n):
                lamp[j] = lam[j]
            for j in range(n):
                acc = 0.0
                for r in range(n):
                    acc += Rx[r, j] * lamp[r]
                lam[j] = acc
    return lam


@njit(cache=True, error_model="numpy")
def rollout(code, table, consts, n_reg, has_reset, lay, x0, ts, Ub, Xb, kff, Kfb, alpha, p, T,
            dT, offs, lo, hi, tw, Un, X, res, roffs):
    """``rollout`` of :mod:`mpdopt_cli.ddp.kernels` on the tape: J of the feedback rollout."""
    P = T.shape[0]
    n = X.shape[1]
    m = Ub.shape[1]
    reg = np.empty(n_reg)
    for j in range(consts.shape[0]):
        reg[j] = consts[j]
    ub = np.empty(m)
    xs = np.empty(n)
    ks = np.empty((_STAGES, n))
    fo = np.empty(n + 1)
    R = np.empty(n)
    Rx = np.empty((n, n))
    Rt = np.empty(n)
    ro = np.empty(2 * n + n * n)
    prev = np.empty(n)
    J = 0.0
    t0 = ts
    for i in range(P):
        a, b = offs[i], offs[i + 1]
        for j in range(n):
            prev[j] = x0[j] if i == 0 else X[a + i - 1, j]
        if i > 0 and has_reset[i]:  # x⁺ = R(x⁻, t_s), as the sweep starts the phase
            _reset_out(code, table, consts, lay, reg, i, X[a + i - 1], Ub[a], p, t0, ro, R, Rx,
                       Rt)
            for j in range(n):
                prev[j] = R[j]
        h = T[i] / (b - a)
        for j in range(n):
            X[a + i, j] = prev[j]
        q = 0.0
        for k in range(b - a):
            node = a + i + k
            for r in range(m):
                du = alpha * kff[a + k, r]
                for j in range(Kfb.shape[2] - n):
                    du += Kfb[a + k, r, n + j] * dT[j]
                for j in range(n):
                    du += Kfb[a + k, r, j] * (X[node, j] - Xb[node, j])
                u = min(max(Ub[a + k, r] + du, lo[r]), hi[r])
                Un[a + k, r] = u
                ub[r] = u
            t = t0 + k * h
            # numba_backend.rk4_step's arithmetic
            run(code, table[i, S_RHS, 0], table[i, S_RHS, 1], consts, X[node], ub, p, t, reg,
                fo, 0.0, lay)
            for j in range(n):
                ks[0, j] = fo[j]
            l0 = fo[n]
            for j in range(n):
                xs[j] = X[node, j] + _A[1] * h * ks[0, j]
            run(code, table[i, S_RHS, 0], table[i, S_RHS, 1], consts, xs, ub, p, t + _C[1] * h,
                reg, fo, 0.0, lay)
            for j in range(n):
                ks[1, j] = fo[j]
            l1 = fo[n]
            for j in range(n):
                xs[j] = X[node, j] + _A[2] * h * ks[1, j]
            run(code, table[i, S_RHS, 0], table[i, S_RHS, 1], consts, xs, ub, p, t + _C[2] * h,
                reg, fo, 0.0, lay)
            for j in range(n):
                ks[2, j] = fo[j]
            l2 = fo[n]
            for j in range(n):
                xs[j] = X[node, j] + _A[3] * h * ks[2, j]
            run(code, table[i, S_RHS, 0], table[i, S_RHS, 1], consts, xs, ub, p, t + _C[3] * h,
                reg, fo, 0.0, lay)
            for j in range(n):
                ks[3, j] = fo[j]
            l3 = fo[n]
            for j in range(n):
                X[node + 1, j] = X[node, j] + h / _D * (_W[0] * ks[0, j] + _W[1] * ks[1, j]
                                                        + _W[2] * ks[2, j] + _W[3] * ks[3, j])
            q += h / _D * (_W[0] * l0 + _W[1] * l1 + _W[2] * l2 + _W[3] * l3)
        te = t0 + T[i]
        nr = roffs[i + 1] - roffs[i]
        po = np.empty(1 + nr)
        run(code, table[i, S_POINT, 0], table[i, S_POINT, 1], consts, X[b + i], Un[b - 1], p, te,
            reg, po, 0.0, lay)
        for j in range(nr):
            res[roffs[i] + j] = po[1 + j]
        J += q + po[0] + tw * T[i]
        t0 = te
    return J
