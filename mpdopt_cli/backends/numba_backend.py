"""The compiled backend: the same sweeps as the reference, generated and jitted.

For each problem the phase functions (the numba dialect of
:mod:`~mpdopt_cli.symbolic.codegen`) and one forward and one adjoint kernel
per phase body (phases with the same expressions share theirs) are written
into one Python module, whose name is the hash of its source, in the cache
folder (``MPDOPT_CACHE_DIR``, default
``~/.cache/mpdopt``); numba compiles it with ``cache=True``, so a second solve
of the same model loads machine code instead of compiling.

The kernels do, step by step, exactly what :mod:`.numpy_backend` does (see
its docstring for the equations); tests hold the two to 1e-12.

A phase with a reset starts at ``reset_{i}`` of the previous phase's end
state at the switch time; the adjoint passes the switch through R_xᵀ and
adds R_tᵀλ to the adjoint of the phase's start.
"""

from __future__ import annotations

import math
import re
import time

import numba  # noqa: F401  (import error → backend unavailable)
import numpy as np

from ..cache import import_source
from ..symbolic.codegen import source_hash
from ..symbolic.compile import adjoint_source
from .base import Backend, node_seeds, node_time_adjoints, node_time_grid, packed_evaluation
from .tableau import RK4, ButcherTableau
from .templates import render

#: The kernels of one phase body, a template (:func:`.templates.render`): ``__I__``
#: the body, ``__STEP__`` its tape-free RK4 step (:func:`rk4_step`), the two
#: adjoint kernels (:func:`backward_source`) and RK4's fragments
#: (:meth:`.tableau.ButcherTableau.fragments`); n and m become literals.
_KERNELS = """
@njit(cache=True, error_model="numpy", inner=True)
def forward_nt___I__(x0, U, p, t0, h, X):
    # The same arithmetic as forward___I__, keeping no stage tape (cost only).
    N = U.shape[0]
    n = X.shape[1]
    xs = np.empty(n, X.dtype)
    ks = np.empty((__STAGES__, n), X.dtype)
    for j in range(n):
        X[0, j] = x0[j]
    q = 0.0 * X[0, 0]
    for k in range(N):
        t = t0 + k * h
        u = U[k]
        __STEP__
    return q


@njit(cache=True, error_model="numpy")
def forward___I__(x0, U, p, t0, h, X, S, K, Ls):
    N = U.shape[0]
    n = X.shape[1]
    for j in range(n):
        X[0, j] = x0[j]
    q = 0.0 * X[0, 0]  # the dtype of the tape: float, or complex for H·p
    for k in range(N):
        t = t0 + k * h
        u = U[k]
        for s in range(__STAGES__):
            if s == 0:
                for j in range(n):
                    S[k, 0, j] = X[k, j]
            else:
                a = __A__
                for j in range(n):
                    S[k, s, j] = X[k, j] + a * h * K[k, s - 1, j]
            c = __C__
            Ls[k, s] = rhs___I__(S[k, s], u, p, t + c * h, K[k, s])
        for j in range(n):
            X[k + 1, j] = X[k, j] + h / __DEN__ * (__KSUM__)
        q += h / __DEN__ * (__LSUM__)
    return q


@njit(cache=True, error_model="numpy")
def backward___I__(S, K, Ls, U, p, t0, h, lam, gU, tgrad):
    n = lam.shape[0]
    m = U.shape[1]
    dt = lam.dtype
    return backward_ws___I__(S, K, Ls, U, p, t0, h, lam, gU, tgrad,
                           np.empty(p.shape[0] + n + 1, dt),
                           np.empty(m, dt), np.empty((__STAGES__, n), dt), np.empty(n, dt),
                           np.empty(n, dt))


__BACKWARDWS__

@njit(cache=True, error_model="numpy")
def backward_seed___I__(S, K, Ls, U, p, t0, h, lam, gU, tgrad, seed):
    # backward___I__ with node-term seeds: seed (N+1, n), ∂c/∂x_k added to λ_k
    # as the sweep reaches node k (node N's before step N - 1, node 0's last).
    n = lam.shape[0]
    m = U.shape[1]
    dt = lam.dtype
    return backward_seedws___I__(S, K, Ls, U, p, t0, h, lam, gU, tgrad,
                               np.empty(p.shape[0] + n + 1, dt),
                               np.empty(m, dt), np.empty((__STAGES__, n), dt), np.empty(n, dt),
                               np.empty(n, dt), seed)


__BACKWARDSEEDWS__"""

#: The adjoint of one phase's steps (``backward_ws___I__``), a template like
#: ``_KERNELS``; rendered plain and with node-term seeds (``backward_seedws___I__``:
#: ``__SEEDARG__`` the extra argument, ``__SEEDSTEP__`` and ``__SEEDEND__``
#: where the seeds enter).
_BACKWARD_WS = """
@njit(cache=True, error_model="numpy", inner=True)
def __KERNEL__(S, K, Ls, U, p, t0, h, lam, gU, tgrad, pw, gk, kbar, Xb, lam_new__SEEDARG__):
    # backward___I__ with its work arrays passed in (callers that run it one
    # step at a time allocate them once).  Each stage's adjoint is one
    # vector-Jacobian product, vjp___I__ of wᵀf + c L with the weights
    # w = k̄_s, c = l̄_s after p in pw.  tgrad: also the adjoints of h and
    # of the phase's start (hbar, sbar; else returned as 0).
    N = U.shape[0]
    n = lam.shape[0]
    m = U.shape[1]
    npar = p.shape[0]
    for j in range(npar):
        pw[j] = p[j]
    hbar = 0.0 * lam[0]
    sbar = 0.0 * lam[0]
    for k in range(N - 1, -1, -1):
        u = U[k]
        __SEEDSTEP__
        for s in range(__STAGES__):
            w = __W__
            for j in range(n):
                kbar[s, j] = w / __DEN__ * h * lam[j]
            if tgrad:
                acc = Ls[k, s]
                for j in range(n):
                    acc += K[k, s, j] * lam[j]
                hbar += w / __DEN__ * acc
        for j in range(n):
            lam_new[j] = lam[j]
        for r in range(m):
            gU[k, r] = 0.0 * lam[0]
        for s in range(__LAST__, -1, -1):
            w = __W__
            c = __C__
            for j in range(n):
                pw[npar + j] = kbar[s, j]
            pw[npar + n] = w / __DEN__ * h
            tb = vjp___I__(S[k, s], u, pw, t0 + (k + c) * h, Xb, gk)
            for c2 in range(m):
                gU[k, c2] += gk[c2]
            for j in range(n):
                lam_new[j] += Xb[j]
            if s > 0:
                a = __A__
                for j in range(n):
                    kbar[s - 1, j] += a * h * Xb[j]
            if tgrad:
                sbar += tb
                hbar += (k + c) * tb
                if s > 0:
                    for j in range(n):
                        hbar += a * K[k, s - 1, j] * Xb[j]
        for j in range(n):
            lam[j] = lam_new[j]
    __SEEDEND__
    return hbar, sbar
"""


def backward_source(i: int, n: int, m: int, tableau: ButcherTableau = RK4) -> dict:
    """The two adjoint kernels of body ``i``, as the values of ``_KERNELS``'s placeholders."""
    sizes = {"n": n, "m": m}
    rk = tableau.fragments()
    plain = render(_BACKWARD_WS, sizes, KERNEL=f"backward_ws_{i}", I=i, SEEDARG="",
                   SEEDSTEP="", SEEDEND="", **rk)
    seeded = render(_BACKWARD_WS, sizes, KERNEL=f"backward_seedws_{i}", I=i, SEEDARG=", seed",
                    SEEDSTEP="for j in range(n):\n    lam[j] += seed[k + 1, j]",
                    SEEDEND="for j in range(n):\n    lam[j] += seed[0, j]", **rk)
    return {"BACKWARDWS": plain.strip("\n"), "BACKWARDSEEDWS": seeded.strip("\n")}


def kernels_source(i: int, n: int, m: int, tableau: ButcherTableau = RK4) -> str:
    """``_KERNELS`` rendered for body ``i`` of a model with n states and m inputs."""
    return render(_KERNELS, {"n": n, "m": m}, I=i, STEP=rk4_step(i, "k", 0, tableau=tableau),
                  KSUM=tableau.weighted_sum("K[k, {s}, j]", {2: "\n" + " " * 46}),
                  LSUM=tableau.weighted_sum("Ls[k, {s}]"),
                  **backward_source(i, n, m, tableau), **tableau.fragments())


def rk4_step(i: int, row: str, indent: int, u: str = "u",
             tableau: ButcherTableau = RK4) -> str:
    """Source of one RK4 step of phase i without a tape, X[row] → X[row + 1].

    With the input ``u`` held and the step's start time t, work arrays xs (n,), ks (4, n)
    and h, n in scope; adds the step's h/6 Σ w_s L_s to q.  Written into the
    cost-only forward sweep and, inline, into the ddp rollout (a call per step
    would not be inlined: the rollout ran 2x slower through one), so both
    integrate with the same arithmetic (``tableau``'s coefficients as literals).
    """
    x = f"X[{row}]"
    lines = [f"l0 = rhs_{i}({x}, {u}, p, t, ks[0])"]
    for s in range(1, tableau.stages):
        a, c = tableau.coupling[s], tableau.nodes[s]
        lines += ["for j in range(n):", f"    xs[j] = X[{row}, j] + {a!r} * h * ks[{s - 1}, j]",
                  f"l{s} = rhs_{i}(xs, {u}, p, t + {c!r} * h, ks[{s}])"]
    den = repr(tableau.denominator)
    lines += ["for j in range(n):",
              f"    X[{row} + 1, j] = X[{row}, j] + h / {den} * ("
              + tableau.weighted_sum("ks[{s}, j]", {2: "\n" + " " * (indent + 38)}),
              # the continuation line's indentation is written with it
              "q += h / " + den + " * (" + tableau.weighted_sum("l{s}") + ")"]
    lines[-2] += ")"
    return "\n".join(" " * indent + line for line in lines)


def residual_offsets(model) -> list[int]:
    """Where each phase's point-constraint residual starts in the packed ``res``
    buffer of the kernels (length P + 1, the last entry its size)."""
    r = [0]
    for ph in model.phases:
        r.append(r[-1] + ph.n_residual)
    return r


def _sweep_source(model) -> str:
    """One compiled call for the whole horizon: every phase forward, the point
    costs, then (when asked) the adjoint back through every phase and dJ/dT.

    ``grad``: 0 J alone, 1 also dJ/dU (``out``'s dJ/dT part then not
    meaningful), 2 also dJ/dT.  ``ts`` is the horizon's absolute start time
    (a float: one compiled signature for every start).

    Phases are unrolled (each has its own functions); step counts are run-time
    inputs (``offs``), so ``--set phases[0].steps=...`` reuses the code.
    """
    P = len(model.phases)
    r = residual_offsets(model)
    lines = ['@njit(cache=True, error_model="numpy")',
             "def sweep(x0, U, p, T, ts, offs, tw, grad, X, S, K, Ls, res, gU, out):",
             "    n = X.shape[1]", "    m = gU.shape[1]", "    dt = X.dtype",
             "    zero = 0.0 * T[0]", "    J = tw * zero"]
    resets = [i for i in range(1, P) if model.phases[i].reset is not None]
    for i in range(P):
        prev = "x0" if i == 0 else f"X[offs[{i}] + {i - 1}]"
        lines += [
            f"    t0_{i} = ts + zero" if i == 0 else f"    t0_{i} = te_{i - 1}",
            f"    a, b = offs[{i}], offs[{i + 1}]",
            f"    h_{i} = T[{i}] / (b - a)",
        ]
        if i in resets:
            # x_start = R(x⁻, t_s), with R_x and R_t kept for the adjoint.
            lines += [f"    R_{i} = np.empty(n, dt)", f"    Rx_{i} = np.empty((n, n), dt)",
                      f"    Rt_{i} = np.empty(n, dt)",
                      f"    reset_{i}({prev}, U[a], p, t0_{i}, R_{i}, Rx_{i}, Rt_{i})"]
            prev = f"R_{i}"
        lines += [
            "    if grad:",
            f"        q = forward_{i}({prev}, U[a:b], p, t0_{i}, h_{i}, X[a + {i}:b + {i + 1}], "
            f"S[a:b], K[a:b], Ls[a:b])",
            "    else:",
            f"        q = forward_nt_{i}({prev}, U[a:b], p, t0_{i}, h_{i}, X[a + {i}:b + {i + 1}])",
            f"    te_{i} = t0_{i} + T[{i}]",
            f"    Phi = point_{i}(X[b + {i}], U[b - 1], p, te_{i}, res[{r[i]}:{r[i + 1]}])",
            f"    out[{i}] = q", f"    out[{P + i}] = Phi", "    J += q + Phi + tw * T[" + str(i) + "]",
        ]
    # A non-finite last node makes J NaN (0·x is 0 for finite x, NaN else):
    # RK4 never makes a non-finite state finite again, so the last node
    # stands for the trajectory and the caller tests J alone.
    # The adjoint calls backward_ws_{i} with work arrays allocated once here,
    # not the allocating wrapper backward_{i}: the same arithmetic, and one
    # function less for numba to compile (and LLVM to optimise again, inlined)
    # per phase body.
    lines += ["    for j in range(n):", f"        J += 0.0 * X[offs[{P}] + {P - 1}, j]",
              "    if not grad:", "        return J",
              "    lam = np.zeros(n, dt)", "    Phx = np.empty(n, dt)", "    Phu = np.empty(m, dt)",
              "    w_pw = np.empty(p.shape[0] + n + 1, dt)", "    w_gk = np.empty(m, dt)",
              f"    w_kbar = np.empty(({RK4.stages}, n), dt)", "    w_Xb = np.empty(n, dt)",
              "    w_lam = np.empty(n, dt)",
              "    after = zero"]
    for i in range(P - 1, -1, -1):
        lines += [
            f"    a, b = offs[{i}], offs[{i + 1}]",
            f"    eb = point_grad_{i}(X[b + {i}], U[b - 1], p, te_{i}, Phx, Phu)",
            "    for j in range(n):",
            "        lam[j] += Phx[j]",
            f"    hb, sb = backward_ws_{i}(S[a:b], K[a:b], Ls[a:b], U[a:b], p, t0_{i}, h_{i}, lam, "
            "gU[a:b], grad > 1, w_pw, w_gk, w_kbar, w_Xb, w_lam)",
            "    for j in range(m):",
            "        gU[b - 1, j] += Phu[j]",
            f"    out[{2 * P + i}] = hb / (b - a) + eb + after + tw",
        ]
        if i in resets:
            lines += ["    for j in range(n):",
                      f"        sb += Rt_{i}[j] * lam[j]",
                      "    for j in range(n):",
                      "        Phx[j] = 0.0 * lam[0]",
                      "        for r in range(n):",
                      f"            Phx[j] += Rx_{i}[r, j] * lam[r]",
                      "    for j in range(n):",
                      "        lam[j] = Phx[j]"]
        lines += ["    after += sb + eb"]
    lines.append("    return J")
    # n and m as literals, as in the kernels
    return render("\n".join(lines) + "\n", {"n": model.n, "m": model.m})


_HEADER = '''"""Generated by mpdopt from a compiled model; safe to delete."""
import math
import numpy
import numpy as np
from mpdopt_cli.backends._numba_env import njit
'''


#: The functions of ``_KERNELS``, one of each per phase body.
KERNEL_NAMES = ("forward_nt", "forward", "backward", "backward_ws", "backward_seed",
                "backward_seedws")


def phase_bodies(model) -> list[int]:
    """For each phase, the phase whose compiled body it shares (``model.bodies``)."""
    return list(model.bodies) or list(range(len(model.phases)))


def body_aliases(names, bodies: list[int]) -> str:
    """Source lines that make each repeated phase's ``names`` those of its body.

    A kernel's text depends on its phase only through the phase functions it
    calls (``rhs_{i}``, ``vjp_{i}``, ...), which a repeated phase shares with
    its body, so the body's compiled kernel serves it: numba compiles each
    kernel once however many phases repeat it.
    """
    return "".join(f"{name}_{i} = {name}_{j}\n" for i, j in enumerate(bodies) if i != j
                   for name in names)


#: Phase functions only compiled code calls (the kernels, the stagewise
#: module): compiled without a CPython wrapper (``inner`` of :func:`njit`).
#: The others (``point``, ``point_grad``, ``reset``) are also called from
#: Python, by :meth:`NumbaBackend._phase_sweeps`.
INNER_FUNCTIONS = ("rhs", "vjp", "jac")


def decorate(source: str) -> str:
    """Every function of ``source`` with the generated modules' decorator."""
    def repl(match):
        base = re.sub(r"_\d+$", "", match.group(1))  # rhs_3 → rhs
        inner = ", inner=True" if base in INNER_FUNCTIONS else ""
        return f'@njit(cache=True, error_model="numpy"{inner})\n{match.group(0)}'
    return re.sub(r"^def (\w+)\(", repl, source, flags=re.M)


def module_source(model) -> str:
    """The whole generated module: phase functions and kernels.

    The kernels are written once per phase body (:func:`phase_bodies`), the
    phases that repeat a body get aliases of its kernels.
    """
    funcs = decorate(model.sources["numba"] + "\n\n" + adjoint_source(model))
    bodies = phase_bodies(model)
    # n and m as literals: loops of known length unroll (2x faster on small n)
    kernels = "".join(kernels_source(j, model.n, model.m) for j in sorted(set(bodies)))
    return (_HEADER + "\n\n" + funcs + "\n" + kernels + "\n" + body_aliases(KERNEL_NAMES, bodies)
            + "\n\n" + _sweep_source(model))


def load_module(model):
    """Import (and so compile or load from cache) the generated module.

    Returns
    -------
    module, bool
        The module and whether it was written now (a cold compile).
    """
    source = module_source(model)
    # Named by the whole module (kernels included), so two mpdopt versions
    # never overwrite each other's code.
    return import_source(f"mpdopt_gen_{source_hash(source)}", source)


class NumbaBackend(Backend):
    """Compiled backend (numba): one call of ``sweep`` per evaluation.

    Runs in float64, or in complex128 when given complex inputs (the
    complex-step Hessian-vector products of :meth:`Layout.hessp`); each
    dtype is compiled on first use.  Tape buffers are allocated once per
    dtype and reused, so an evaluation allocates only its results.

    With node terms (:class:`~mpdopt_cli.backends.base.NodeTerms`) an
    evaluation runs the per-phase kernels instead (forward with tape, the
    hook, then ``backward_seed`` with the hook's seeds): the fused sweep has
    no place to stop between its two halves.
    """

    name = "numba"
    complex_ok = True

    def __init__(self, model) -> None:
        super().__init__(model)
        start = time.perf_counter()
        self.module, self.cold = load_module(model)
        self._sweep = self.module.sweep
        self._res = residual_offsets(model)
        self._p = np.ascontiguousarray(model.p, dtype=float)
        self._time_weight = float(model.symbolic.time_weight)
        self._resized()
        self._warm()
        self.compile_time = time.perf_counter() - start

    def _resized(self) -> None:
        # Step counts are run-time inputs of the kernels (offs): only the
        # buffers depend on them.
        self._offs = np.concatenate([[0], np.cumsum(self.steps)]).astype(np.int64)
        self._buffers: dict[str, tuple] = {}
        self._x0 = np.ascontiguousarray(self.x0, dtype=float)

    def _warm(self) -> None:
        """Trigger compilation (or the cache load) of every function now."""
        m = self.model
        U = [np.zeros((N, m.m)) for N in self.steps]
        T = np.array([ph.duration for ph in m.phases])
        with np.errstate(all="ignore"):
            self.evaluate(U, T, gradient=True)
            self.cost(U, T)

    def _buffers_for(self, dtype) -> tuple:
        key = np.dtype(dtype).char
        if key not in self._buffers:
            model = self.model
            total, P, n, m = int(self._offs[-1]), len(model.phases), model.n, model.m
            ns = RK4.stages
            self._buffers[key] = (np.empty((total + P, n), dtype),   # X: nodes
                                  np.empty((total, ns, n), dtype),   # S: stage inputs
                                  np.empty((total, ns, n), dtype),   # K: stage slopes
                                  np.empty((total, ns), dtype),      # Ls: stage L
                                  np.empty(int(self._res[-1]), dtype),
                                  np.empty((total, m), dtype),       # gU
                                  np.empty(3 * P, dtype))            # q, Φ, dJ/dT
        return self._buffers[key]

    def _float_sweep(self, controls, durations, p, gradient: int):
        """One float64 sweep; (J or inf, the buffers).

        ``gradient``: 0 J alone, 1 also dJ/dU, 2 also dJ/dT (the sweep's
        ``grad``; always an int, so one compiled signature serves all).

        ``controls`` is the list of U_i, or all phases' inputs as one (K, m)
        array.  J is finite only with a finite trajectory (the sweep makes it
        NaN otherwise, from the last node).
        """
        m = self.model.m
        if isinstance(controls, np.ndarray):
            U = controls
        else:
            # the row count from the steps: with no controls (m = 0) -1 is undefined
            U = (np.concatenate(controls) if len(controls) > 1 else controls[0]).reshape(
                int(self._offs[-1]), m)
        U = np.ascontiguousarray(U, dtype=float)
        T = np.ascontiguousarray(durations, dtype=float)
        buffers = self._buffers_for(np.float64)
        # (compiled code sets no floating-point flags numpy would warn about)
        J = self._sweep(self._x0, U, self._p if p is None else np.asarray(p, float), T,
                        float(self.t0), self._offs, self._time_weight, gradient, *buffers)
        if not math.isfinite(J):
            return np.inf, buffers
        return float(J), buffers

    def cost(self, controls, durations, p=None, node_terms=None) -> float:
        """J alone: one forward sweep without tape, and no result arrays
        (``controls`` as in :meth:`_float_sweep`)."""
        if node_terms is not None:
            return super().cost(controls, durations, p, node_terms)
        return self._float_sweep(controls, durations, p, 0)[0]

    def cost_and_gradient(self, controls, durations, p=None, *, durations_gradient=True):
        """J, dJ/dU (K, m) over all phases' steps and dJ/dT (P,), in float64.

        What an optimiser needs and nothing else (no states or residuals
        copied out); ``(inf, None, None)`` where the trajectory is not finite.
        Without ``durations_gradient`` the adjoint skips the step's and the
        start times' terms and dJ/dT is not meaningful (for a decision vector
        without durations).
        """
        J, (X, S, K, Ls, res, gU, out) = self._float_sweep(controls, durations, p,
                                                           2 if durations_gradient else 1)
        if J == np.inf:
            return np.inf, None, None
        return J, gU.copy(), out[2 * len(self.model.phases):].copy()

    def evaluate(self, controls, durations, p=None, *, gradient=True, node_terms=None):
        model = self.model
        dtype = np.result_type(durations, *controls, float)
        p = np.ascontiguousarray(model.p if p is None else p, dtype=dtype)
        T = np.ascontiguousarray(durations, dtype)
        m, P = model.m, len(model.phases)
        U = (np.concatenate([np.asarray(c, dtype).reshape(N, m)
                             for c, N in zip(controls, self.steps)])
             if P > 1 else np.ascontiguousarray(controls[0], dtype).reshape(int(self._offs[-1]), m))
        X, S, K, Ls, res, gU, out = self._buffers_for(dtype)
        with np.errstate(all="ignore"):
            if node_terms is None:
                cost = self._sweep(self.x0.astype(dtype), U, p, T, float(self.t0), self._offs,
                                   float(model.symbolic.time_weight), 2 if gradient else 0,
                                   X, S, K, Ls, res, gU, out)
            else:  # (the node terms' share of the cost is part of it)
                cost = self._phase_sweeps(U, p, T, gradient, node_terms,
                                          self._buffers_for(dtype))[0]
        return packed_evaluation(model, X, self._offs, self._res, self.steps, float(self.t0), T, cost,
                                 out, res, gU, gradient, dtype)

    def _phase_sweeps(self, U, p, T, gradient, hook, buffers):
        """The fused sweep's work phase by phase, with the node hook between the halves.

        Fills the same buffers as ``sweep`` (``out``: q, Φ, dJ/dT); the
        hook's dx seeds enter the adjoint through ``backward_seed``, its du
        is added to dJ/dU and its dt to the adjoints of each phase's step
        and start.

        Returns
        -------
        (J, node cost)
            J includes the node cost; NaN when the trajectory is not finite
            (the hook is then not run).
        """
        mod, model = self.module, self.model
        X, S, K, Ls, res, gU, out = buffers
        P, n, m = len(model.phases), model.n, model.m
        offs, r = self._offs, self._res
        dtype = X.dtype
        tw = float(model.symbolic.time_weight)
        zero = 0.0 * T[0]
        t_start = [self.t0 + zero]
        J = tw * zero
        x = self.x0.astype(dtype)
        jumps = {}
        for i in range(P):
            a, b = int(offs[i]), int(offs[i + 1])
            h = T[i] / (b - a)
            Xi = X[a + i:b + i + 1]
            if i and model.phases[i].reset is not None:
                R, Rx, Rt = np.empty(n, dtype), np.empty((n, n), dtype), np.empty(n, dtype)
                getattr(mod, f"reset_{i}")(x, U[a], p, t_start[i], R, Rx, Rt)
                x, jumps[i] = R, (Rx, Rt)
            q = getattr(mod, f"forward_{i}")(x, U[a:b], p, t_start[i], h, Xi, S[a:b], K[a:b],
                                             Ls[a:b])
            te = t_start[i] + T[i]
            Phi = getattr(mod, f"point_{i}")(X[b + i], U[b - 1], p, te, res[r[i]:r[i + 1]])
            out[i], out[P + i] = q, Phi
            J += q + Phi + tw * T[i]
            t_start.append(te)
            x = X[b + i]
        states = [X[offs[i] + i:offs[i + 1] + i + 1] for i in range(P)]
        if not all(np.isfinite(s).all() for s in states):
            return np.nan, np.nan
        controls = [U[offs[i]:offs[i + 1]] for i in range(P)]
        times = [node_time_grid(t_start[i], T[i], self.steps[i]) for i in range(P)]
        terms = hook([s.copy() for s in states], [c.copy() for c in controls], times, p.copy())
        dx, du, dt = node_seeds(terms, self.steps, n, m)
        J += terms.cost
        if not gradient:
            return J, terms.cost
        hs, ss = node_time_adjoints(dt)
        lam = np.zeros(n, dtype)
        Phx, Phu = np.empty(n, dtype), np.empty(m, dtype)
        after = zero
        for i in range(P - 1, -1, -1):
            a, b = int(offs[i]), int(offs[i + 1])
            h = T[i] / (b - a)
            eb = getattr(mod, f"point_grad_{i}")(X[b + i], U[b - 1], p, t_start[i + 1], Phx, Phu)
            lam += Phx
            seed = np.ascontiguousarray(dx[i], dtype)
            hb, sb = getattr(mod, f"backward_seed_{i}")(S[a:b], K[a:b], Ls[a:b], U[a:b], p,
                                                        t_start[i], h, lam, gU[a:b], True, seed)
            gU[b - 1] += Phu
            gU[a:b] += du[i]
            hb, sb = hb + hs[i], sb + ss[i]
            out[2 * P + i] = hb / (b - a) + eb + after + tw
            if i in jumps:
                Rx, Rt = jumps[i]
                sb = sb + Rt @ lam
                lam = Rx.T @ lam
            after += sb + eb
        return J, terms.cost
