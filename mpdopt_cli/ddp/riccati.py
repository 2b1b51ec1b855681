"""The backward Riccati recursion of the stagewise Newton step (numba).

The same code for every model (compiled once per machine, numba's cache;
:func:`sized_riccati` compiles a copy per block size):
the quadratic model Σ_k g_kᵀδu_k + ½ [δx; δu]ᵀ∇²H_k[δx; δu] + ½ δ|δu_k|² on
the linearised dynamics δx_{k+1} = A_k δx_k + B_k δu_k, δx_0 = 0, is
minimised by δu_k = k_k + K_k δx_k (Dunn & Bertsekas, JOTA 63, 1989): the
Newton step of J(U) with its Hessian shifted by δI (the shift on the
controls alone is exactly that, Levenberg-Marquardt's), on the controls
not held at a bound.  Plain loops: the blocks are a few rows wide, where
BLAS calls would cost more than the arithmetic.
"""

import inspect
import math
from functools import lru_cache

import numpy as np
from ..backends._numba_env import njit

from ..cache import import_source
from ..symbolic.codegen import source_hash
from ..backends.templates import render


@njit(cache=True, error_model="numpy")
def riccati(A, B, H, gu, g_aug, delta, U, lo, hi, kff, Kfb, S0, s0):
    """Gains of the Newton step, written into ``kff`` and ``Kfb``.

    Parameters
    ----------
    A : ndarray, shape (K, n, n)
        ∂x_{k+1}/∂x_k of every step.
    B : ndarray, shape (K, n, m)
        ∂x_{k+1}/∂u_k.
    H : ndarray, shape (K, n + m, n + m)
        ∇²H_k with respect to (x_k, u_k).
    gu : ndarray, shape (K, m)
        dJ/du_k.
    g_aug : ndarray, shape (K, n)
        The stage's linear term on the state (0 on the model's states, whose
        gradient the costate carries; ∂H_k/∂T on duration states).
    delta : float
        Shift δ added to the controls' diagonal of every ∇²H_k, so to the
        Hessian of J(U) (0: the exact model).
    U : ndarray, shape (K, m)
        The nominal inputs (a component at a bound of ``lo``/``hi`` that
        the model's gradient pushes against is held there).
    lo, hi : ndarray, shape (m,)
        Input bounds (±inf: none).
    kff : ndarray, shape (K, m)
        Out: feed-forward k_k.
    Kfb : ndarray, shape (K, m, n)
        Out: feedback K_k.
    S0, s0 : ndarray, shapes (n, n) and (n,)
        Out: the model's value at the start, ½ δxᵀS0δx + s0ᵀδx.

    Returns
    -------
    ok : bool
        False when some Q_uu is not positive definite (the model has no
        minimum: raise δ).
    d1, d2 : float
        The model's change for a step α is α d1 + α² d2.
    """
    Kn = B.shape[0]
    n = B.shape[1]
    m = B.shape[2]
    S = np.zeros((n, n))
    s = np.zeros(n)
    SA = np.empty((n, n))
    SB = np.empty((n, m))
    Qxx = np.empty((n, n))
    Quu = np.empty((m, m))
    Qux = np.empty((m, n))
    qx = np.empty(n)
    qu = np.empty(m)
    L = np.empty((m, m))
    free = np.empty(m, np.bool_)
    idx = np.empty(m, np.int64)
    rhs = np.empty(n + 1)
    d1 = 0.0
    d2 = 0.0
    for k in range(Kn - 1, -1, -1):
        for a in range(n):
            for b in range(n):
                acc = 0.0
                for c in range(n):
                    acc += S[a, c] * A[k, c, b]
                SA[a, b] = acc
            for b in range(m):
                acc = 0.0
                for c in range(n):
                    acc += S[a, c] * B[k, c, b]
                SB[a, b] = acc
        for a in range(n):
            acc = g_aug[k, a]
            for c in range(n):
                acc += A[k, c, a] * s[c]
            qx[a] = acc
            for b in range(a, n):
                acc = 0.5 * (H[k, a, b] + H[k, b, a])
                for c in range(n):
                    acc += A[k, c, a] * SA[c, b]
                Qxx[a, b] = acc
                Qxx[b, a] = acc
        for a in range(m):
            acc = gu[k, a]
            for c in range(n):
                acc += B[k, c, a] * s[c]
            qu[a] = acc
            for b in range(a, m):
                acc = 0.5 * (H[k, n + a, n + b] + H[k, n + b, n + a]) + (
                    delta if a == b else 0.0)
                for c in range(n):
                    acc += B[k, c, a] * SB[c, b]
                Quu[a, b] = acc
                Quu[b, a] = acc
            for b in range(n):
                acc = 0.5 * (H[k, n + a, b] + H[k, b, n + a])
                for c in range(n):
                    acc += B[k, c, a] * SA[c, b]
                Qux[a, b] = acc
        # Controls held at a bound that the gradient pushes against stay put.
        # an int64, not the literal 0: numba would compile _cholesky and
        # _cholesky_solve once more for a Literal[int](0) argument
        nf = np.int64(0)
        for a in range(m):
            held = (U[k, a] <= lo[a] and qu[a] > 0.0) or (U[k, a] >= hi[a] and qu[a] < 0.0)
            free[a] = not held
            if not held:
                idx[nf] = a
                nf += 1
        # Cholesky of the free block of Q_uu (δ already added).
        if not _cholesky(Quu, idx, nf, 0.0, L):
            return False, 0.0, 0.0
        for a in range(m):
            kff[k, a] = 0.0
            for b in range(n):
                Kfb[k, a, b] = 0.0
        # Solve (L Lᵀ) [k K] = -[q_u Q_ux] column by column.
        for col in range(n + 1):
            for a in range(nf):
                rhs[a] = -(qu[idx[a]] if col == n else Qux[idx[a], col])
            _cholesky_solve(L, nf, rhs)
            for a in range(nf):
                if col == n:
                    kff[k, idx[a]] = rhs[a]
                else:
                    Kfb[k, idx[a], col] = rhs[a]
        # V'' and V' of the step:
        # S = Qxx + KᵀQuuK + KᵀQux + QuxᵀK,  s = qx + KᵀQuu k + Kᵀq_u + Quxᵀk.
        for a in range(m):
            acc = 0.0
            for b in range(m):
                acc += Quu[a, b] * kff[k, b]
            d1 += kff[k, a] * qu[a]
            d2 += 0.5 * kff[k, a] * acc
        for a in range(n):
            acc = qx[a]
            for r in range(m):
                t = qu[r]
                for c in range(m):
                    t += Quu[r, c] * kff[k, c]
                acc += Kfb[k, r, a] * t + Qux[r, a] * kff[k, r]
            s[a] = acc
            for b in range(a, n):
                acc = Qxx[a, b]
                for r in range(m):
                    t = Qux[r, b]
                    for c in range(m):
                        t += Quu[r, c] * Kfb[k, c, b]
                    acc += Kfb[k, r, a] * t + Qux[r, a] * Kfb[k, r, b]
                S[a, b] = acc
                S[b, a] = acc
    for a in range(n):
        s0[a] = s[a]
        for b in range(n):
            S0[a, b] = S[a, b]
    return True, d1, d2


@njit(cache=True, error_model="numpy")
def shifted_newton_step(M, r, last, schedule, dz):
    """dz = -(M + δI)⁻¹ r for symmetric M (a few rows), δ on the inertia schedule.

    ``schedule`` = (first, least, most, first_growth, growth, memory), the
    fields of :class:`mpdopt_cli.ddp.method.InertiaSchedule` (its
    :meth:`~mpdopt_cli.ddp.method.InertiaSchedule.constants`): δ = 0 if M
    is positive definite; else ``first`` when ``last`` is 0, or ``last`` /
    memory (at least ``least``); then ×first_growth when ``last`` is 0 and
    ×growth otherwise, until the Cholesky factorisation of M + δI succeeds.

    Returns
    -------
    float
        The δ used, or -1 when none up to ``most`` works (M not finite).
    """
    first, least, most, first_growth, growth, memory = schedule
    n = M.shape[0]
    L = np.zeros((n, n))
    every = np.arange(n)
    delta = 0.0
    while not _cholesky(M, every, n, delta, L):
        if delta == 0.0:
            delta = first if last == 0.0 else max(least, last / memory)
        else:
            delta *= first_growth if last == 0.0 else growth
        if delta > most:
            return -1.0
    for i in range(n):
        dz[i] = -r[i]
    _cholesky_solve(L, n, dz)
    return delta


@njit(cache=True, error_model="numpy")
def _cholesky(M, idx, nf, shift, L):
    """L Lᵀ = M[idx, idx] + shift I on the first nf indices; False if not positive definite."""
    for a in range(nf):
        for b in range(a + 1):
            acc = M[idx[a], idx[b]] + (shift if a == b else 0.0)
            for c in range(b):
                acc -= L[a, c] * L[b, c]
            if a == b:
                if not (acc > 0.0):  # also catches NaN
                    return False
                L[a, a] = math.sqrt(acc)
            else:
                L[a, b] = acc / L[b, b]
    return True


@njit(cache=True, error_model="numpy")
def _cholesky_solve(L, nf, x):
    """x ← (L Lᵀ)⁻¹ x on the first nf entries, in place (L from ``_cholesky``)."""
    for a in range(nf):
        acc = x[a]
        for c in range(a):
            acc -= L[a, c] * x[c]
        x[a] = acc / L[a, a]
    for a in range(nf - 1, -1, -1):
        acc = x[a]
        for c in range(a + 1, nf):
            acc -= L[c, a] * x[c]
        x[a] = acc / L[a, a]


@lru_cache(maxsize=None)
def sized_riccati(n: int, m: int):
    """:func:`riccati` compiled with n and m as literals.

    Its loops over the rows of a block then have a known length and unroll
    (about 2x faster at n = 4, m = 1; the same arithmetic, tested).  One
    generated module per size in the cache folder, shared by every model
    of that size.  Its source is :func:`riccati`'s, its size assignments
    (``n = B.shape[1]``, ``m = B.shape[2]``) made literals by the renderer
    of the kernel templates.
    """
    body = render(inspect.getsource(riccati.py_func), {"n": n, "m": m})
    source = ('"""Generated by mpdopt: the Riccati recursion for one size; safe to delete."""\n'
              "import math\nimport numpy as np\nfrom mpdopt_cli.backends._numba_env import njit\n"
              "from mpdopt_cli.ddp.riccati import _cholesky, _cholesky_solve\n\n\n" + body)
    return import_source(f"mpdopt_riccati_{n}_{m}_{source_hash(source)}", source)[0].riccati
