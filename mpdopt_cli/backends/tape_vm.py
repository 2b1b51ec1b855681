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
            for s in range(4):
                if s == 0:
                    for j in range(n):
                        S[a + k, 0, j] = X[r, j]
                else:
                    c = 1.0 if s == 3 else 0.5
                    for j in range(n):
                        S[a + k, s, j] = X[r, j] + c * h * K[a + k, s - 1, j]
                c = 0.0 if s == 0 else (1.0 if s == 3 else 0.5)
                for j in range(n):
                    xs[j] = S[a + k, s, j]
                run(code, table[i, RHS, 0], table[i, RHS, 1], consts, xs, u, p, t + c * h,
                    reg, fo, iu, lay)
                for j in range(n):
                    K[a + k, s, j] = fo[j]
                Ls[a + k, s] = fo[n]
            for j in range(n):
                X[r + 1, j] = X[r, j] + h / 6.0 * (K[a + k, 0, j] + 2.0 * K[a + k, 1, j]
                                                   + 2.0 * K[a + k, 2, j] + K[a + k, 3, j])
            q += h / 6.0 * (Ls[a + k, 0] + 2.0 * Ls[a + k, 1] + 2.0 * Ls[a + k, 2]
                            + Ls[a + k, 3])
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
    kbar = np.empty((4, n), dt)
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
            for s in range(4):
                w = 1.0 if (s == 0 or s == 3) else 2.0
                for j in range(n):
                    kbar[s, j] = w / 6.0 * h * lam[j]
                acc = Ls[a + k, s]
                for j in range(n):
                    acc += K[a + k, s, j] * lam[j]
                hbar += w / 6.0 * acc
            for j in range(n):
                lam_new[j] = lam[j]
            for r in range(m):
                gU[a + k, r] = zero
            for s in range(3, -1, -1):
                w = 1.0 if (s == 0 or s == 3) else 2.0
                c = 0.0 if s == 0 else (1.0 if s == 3 else 0.5)
                for j in range(n):
                    pw[npar + j] = kbar[s, j]
                    xs[j] = S[a + k, s, j]
                pw[npar + n] = w / 6.0 * h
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
                    c2 = 1.0 if s == 3 else 0.5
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
