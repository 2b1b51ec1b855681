"""The tape backend: the compiled sweeps without compiling anything per model.

The model's phase functions are lowered to a register program
(:mod:`mpdopt_cli.symbolic.tape`, milliseconds, cached beside the model's
source) and run by the interpreter of :mod:`.tape_vm`, whose machine code
numba compiled once for the installation.  A new model therefore starts
solving at once; each evaluation is slower than the specialised kernels of
:mod:`.numba_backend` by the interpretation (``bench/tape.md``).

Same J and gradient as the numpy reference (tests hold them to 1e-12), in
float64 or complex128 (the complex-step products of
:meth:`~mpdopt_cli.backends.layout.Layout.hessp`), with resets, descriptor
phases (their E⁻¹N is symbolic, as for every backend) and node terms.
"""

from __future__ import annotations

import math
import time

import numba  # noqa: F401  (import error → backend unavailable)
import numpy as np

from ..cache import cache_dir
from ..symbolic.codegen import source_hash
from ..symbolic.tape import TapeError, model_program, stage_program
from . import tape_vm
from .base import Backend, node_seeds, node_time_adjoints, node_time_grid, packed_evaluation
from ..ddp.kernels import Stagewise
from ..ddp.riccati import riccati


def auto_backend(model, method: str = "auto") -> str:
    """The backend that ``backend = "auto"`` runs for ``model``: "numba" or "tape".

    The specialised kernels (``"numba"``) where they are compiled for this
    model and this method (:func:`kernels_ready`: a solve with them, or the
    background compile that ``mpdopt solve`` starts after a solve on the
    tape, finished), or where the method is ``newton-cg`` (its complex-step
    products are not held to the compiled rounding); else the tape, which
    compiles nothing per model and gives the same J and gradient, the same
    stage data and so the same iterations of ddp and of the line-search
    methods (lbfgs, cg, sd) as the compiled kernels.  A model the tape
    cannot represent (:class:`~mpdopt_cli.symbolic.tape.TapeError`) gets
    numba.  A closed loop (:func:`mpdopt_cli.mpc.run_mpc`) does not ask:
    it solves its model at every sample, so it compiles the kernels before
    the loop starts.

    Parameters
    ----------
    model : CompiledModel
    method : str
        The problem's ``solver.method`` as written (``"auto"`` included).
    """
    if method == "newton-cg" or kernels_ready(model, method):
        return "numba"
    try:
        model_program(model)  # (cached: the backend reads it back)
    except TapeError:
        return "numba"
    return "tape"


def _ready_name(model, method: str) -> str:
    from .numba_backend import module_source

    return f"ready_{source_hash(module_source(model))}_{method}.txt"


def kernels_ready(model, method: str) -> bool:
    """Whether the compiled kernels of ``model`` for ``method`` are in the cache.

    True once a solve on the numba backend has compiled (or loaded) every
    kernel the file's ``method`` calls (:func:`mark_ready`).
    """
    return (cache_dir() / _ready_name(model, method)).is_file()


def mark_ready(model, method: str) -> None:
    """Record that the kernels of ``model`` for ``method`` are compiled.

    Called after the numba backend has compiled and run every kernel the
    method needs; :func:`auto_backend` reads it.  An unwritable cache folder
    records nothing (noticed once by :mod:`mpdopt_cli.cache`).
    """
    from ..cache import write_text

    write_text(_ready_name(model, method), f"{method}\n")


class TapeBackend(Backend):
    """Interpreted backend: one forward and one adjoint call of :mod:`.tape_vm` per evaluation.

    Raises
    ------
    mpdopt_cli.symbolic.tape.TapeError
        When an expression of the model has no instruction (the caller
        chooses another backend).
    """

    name = "tape"
    complex_ok = True

    def __init__(self, model) -> None:
        super().__init__(model)
        start = time.perf_counter()
        self.program = model_program(model)
        prog = self.program
        self._args = (prog.code, prog.table, prog.consts, int(prog.n_reg), prog.has_reset,
                      prog.lay)
        # where each phase's point residual starts in the packed ``res`` buffer
        self._res = np.concatenate([[0], np.cumsum([ph.n_residual for ph in model.phases])]
                                   ).astype(np.int64)
        self._p = np.ascontiguousarray(model.p, dtype=float)
        self._time_weight = float(model.symbolic.time_weight)
        self._resized()
        # the interpreter's machine code is loaded (or, once per
        # installation, compiled) by its first call: made here, so that it
        # counts as compile time and no solve pays it
        U = [np.zeros((N, model.m)) for N in self.steps]
        T = np.array([ph.duration for ph in model.phases])
        with np.errstate(all="ignore"):
            self.evaluate(U, T, gradient=True)
            self.cost(U, T)
        self.compile_time = time.perf_counter() - start

    def stagewise(self, durations: bool = False, *, x0=None, t0: float = 0.0, steps=None):
        """The ddp method's stage kernels on the tape (:class:`TapeStagewise`)."""
        return TapeStagewise(self.model, None, durations, x0=x0, t0=t0, steps=steps)

    def _resized(self) -> None:
        self._offs = np.concatenate([[0], np.cumsum(self.steps)]).astype(np.int64)
        self._buffers: dict[str, tuple] = {}
        self._x0 = np.ascontiguousarray(self.x0, dtype=float)

    def _buffers_for(self, dtype) -> tuple:
        key = np.dtype(dtype).char
        if key not in self._buffers:
            model = self.model
            total, P, n, m = int(self._offs[-1]), len(model.phases), model.n, model.m
            self._buffers[key] = (np.zeros((total + P, n), dtype),   # X: nodes
                                  np.zeros((total, 4, n), dtype),    # S: stage inputs
                                  np.zeros((total, 4, n), dtype),    # K: stage slopes
                                  np.zeros((total, 4), dtype),       # Ls: stage L
                                  np.zeros(int(self._res[-1]), dtype),
                                  np.zeros((P, 2 * n + n * n), dtype),  # reset R, R_x, R_t
                                  np.zeros((total, m), dtype),       # gU
                                  np.zeros(3 * P, dtype))            # q, Φ, dJ/dT
        return self._buffers[key]

    def _sweep(self, U, p, T, dtype, gradient: bool):
        """Forward (and adjoint) over every phase; (J, buffers)."""
        X, S, K, Ls, res, RO, gU, out = buffers = self._buffers_for(dtype)
        iu = 1j if np.dtype(dtype).kind == "c" else 0.0
        x0 = self._x0.astype(dtype)
        tw = self._time_weight
        J = tape_vm.forward(*self._args, x0, U, p, T, float(self.t0), self._offs, tw, X, S, K,
                            Ls, res, self._res, RO, out, iu)
        if gradient:
            tape_vm.backward(*self._args, U, p, T, float(self.t0), self._offs, tw, X, S, K, Ls,
                             RO, gU, out, False, X, np.zeros((2, len(T)), dtype), iu)
        return J, buffers

    def _flat_inputs(self, controls, durations, p, dtype):
        m = self.model.m
        if isinstance(controls, np.ndarray):
            U = controls
        else:
            U = (np.concatenate(controls) if len(controls) > 1 else controls[0])
        U = np.ascontiguousarray(np.asarray(U, dtype).reshape(int(self._offs[-1]), m))
        T = np.ascontiguousarray(durations, dtype)
        p = np.ascontiguousarray(self._p if p is None else p, dtype)
        return U, T, p

    def cost(self, controls, durations, p=None, node_terms=None) -> float:
        """J alone (``controls`` a list of U_i or all phases' inputs as one (K, m) array)."""
        if node_terms is not None:
            return super().cost(controls, durations, p, node_terms)
        U, T, p = self._flat_inputs(controls, durations, p, np.float64)
        J, _ = self._sweep(U, p, T, np.float64, False)
        return float(J) if math.isfinite(J) else np.inf

    def cost_and_gradient(self, controls, durations, p=None, *, durations_gradient=True):
        """J, dJ/dU (K, m) and dJ/dT (P,) in float64; ``(inf, None, None)`` if not finite."""
        U, T, p = self._flat_inputs(controls, durations, p, np.float64)
        J, (X, S, K, Ls, res, RO, gU, out) = self._sweep(U, p, T, np.float64, True)
        if not math.isfinite(J):
            return np.inf, None, None
        return float(J), gU.copy(), out[2 * len(self.model.phases):].copy()

    def evaluate(self, controls, durations, p=None, *, gradient=True, node_terms=None):
        model = self.model
        dtype = np.result_type(durations, *controls, float)
        if p is not None:
            dtype = np.result_type(dtype, p)
        U, T, p = self._flat_inputs(controls, durations, p, dtype)
        with np.errstate(all="ignore"):
            if node_terms is None:
                cost, buffers = self._sweep(U, p, T, dtype, gradient)
            else:  # (the node terms' share of the cost is part of it)
                cost, _, buffers = self._seeded(U, p, T, dtype, gradient, node_terms)
        X, S, K, Ls, res, RO, gU, out = buffers
        return packed_evaluation(model, X, self._offs, self._res, self.steps, float(self.t0), T, cost,
                                 out, res, gU, gradient, dtype)

    def _seeded(self, U, p, T, dtype, gradient, hook):
        """Forward, the node hook on its states, then the adjoint with the hook's seeds.

        Returns
        -------
        (J, node cost, buffers)
            J includes the node cost; NaN when the trajectory is not finite
            (the hook is then not run).
        """
        model = self.model
        X, S, K, Ls, res, RO, gU, out = buffers = self._buffers_for(dtype)
        P, n, m, offs = len(model.phases), model.n, model.m, self._offs
        iu = 1j if np.dtype(dtype).kind == "c" else 0.0
        tw = self._time_weight
        J = tape_vm.forward(*self._args, self._x0.astype(dtype), U, p, T, float(self.t0), offs,
                            tw, X, S, K, Ls, res, self._res, RO, out, iu)
        states = [X[offs[i] + i:offs[i + 1] + i + 1] for i in range(P)]
        if not all(np.isfinite(s).all() for s in states):
            return np.nan, np.nan, buffers
        controls = [U[offs[i]:offs[i + 1]] for i in range(P)]
        t_start = self.t0 + np.concatenate([[0.0], np.cumsum(T)]).astype(dtype)
        times = [node_time_grid(t_start[i], T[i], self.steps[i]) for i in range(P)]
        terms = hook([s.copy() for s in states], [c.copy() for c in controls], times, p.copy())
        dx, du, dt = node_seeds(terms, self.steps, n, m)
        J = J + terms.cost
        if not gradient:
            return J, terms.cost, buffers
        seed = np.zeros_like(X)
        for i in range(P):
            seed[offs[i] + i:offs[i + 1] + i + 1] = dx[i]
        hs, ss = node_time_adjoints(dt)
        tseed = np.ascontiguousarray(np.stack([hs, ss]), dtype)
        tape_vm.backward(*self._args, U, p, T, float(self.t0), offs, tw, X, S, K, Ls, RO, gU,
                         out, True, seed, tseed, iu)
        for i in range(P):
            gU[offs[i]:offs[i + 1]] += du[i]
        return J, terms.cost, buffers


class TapeStagewise(Stagewise):
    """:class:`~mpdopt_cli.ddp.kernels.Stagewise` with its kernels interpreted: nothing compiled per model.

    The stage data and the rollout run :mod:`.tape_vm`'s generic kernels on
    the model's :func:`~mpdopt_cli.symbolic.tape.stage_program`, the
    recursion is the generic :func:`.riccati.riccati` (compiled once per
    installation, sizes at run time): A, B, ∇²H, dJ/dU, the gains and the
    rollout's J are those of the compiled kernels bit for bit, so ddp takes
    the same iterations on either.
    """

    def _load(self, sweep_module) -> None:
        model = self.model
        stage = stage_program(model)
        prog = stage.program
        self.program = stage
        self._args = (prog.code, prog.table, prog.consts, int(prog.n_reg), prog.has_reset,
                      prog.lay)
        self._act = (stage.act, stage.nact)
        self._riccati = riccati
        self.module = None

    def _start(self, x0, t0, steps) -> None:
        super()._start(x0, t0, steps)
        n_aug = self.model.n + self.n_dur  # the state, and the durations when the recursion has them
        # the kernel's arrays before a reset, of its rank where no phase has one
        self._pre = ((self.Apre, self.Bpre) if self.Apre is not None
                     else (np.zeros((1, n_aug, n_aug)), np.zeros((1, n_aug, self.model.m))))
        self._roffs = np.concatenate([[0], np.cumsum([ph.n_residual for ph in self.model.phases])]
                                     ).astype(np.int64)

    def data(self, U, X, T, p, seed=None):
        seed = np.zeros(X.shape) if seed is None else np.ascontiguousarray(seed, float)
        tape_vm.stage_data(*self._args, *self._act, X, U, p, np.ascontiguousarray(T, float),
                           self.offs, self.A, self.B, self.H, self.gu, self.g_aug, self.t0, seed,
                           self.n_dur, *self._pre)
        return self.gu

    def rollout(self, U, X, alpha, T, p, lo, hi, U_new, X_new, dT=None) -> float:
        dT = np.zeros(len(T)) if dT is None else np.ascontiguousarray(dT, float)
        return tape_vm.rollout(*self._args, self.x0, self.t0, U, X, self.kff, self.Kfb,
                               float(alpha), p, np.ascontiguousarray(T, float), dT, self.offs, lo,
                               hi, self.time_weight, U_new, X_new, self.res, self._roffs)
