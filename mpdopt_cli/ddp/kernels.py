"""Stagewise derivatives, a Riccati recursion and a feedback rollout (numba).

What the ``ddp`` method (:mod:`mpdopt_cli.ddp.method`) needs beyond one
sweep, generated per model into a second module beside the sweep's (it
imports that module's phase functions and RK4 kernels, so both integrate
with the very same arithmetic):

``stage_data_real``
    For every step k of the horizon, the RK4 step map x_{k+1} = F_k(x_k, u_k)
    linearised, A_k = ∂F/∂x and B_k = ∂F/∂u, and the Hessian of the step's
    Hamiltonian H_k = ℓ_k + Φ_k + λ_{k+1}ᵀF_k with respect to (x_k, u_k),
    where ℓ_k is the step's quadrature of L, Φ_k the point cost when step k
    ends a phase (a function of F_k(x_k, u_k) and u_k) and λ_{k+1} the
    adjoint of the nominal trajectory.  One real pass per step: the stages
    forward with their Jacobians carried as tangents, the step's adjoint
    back, and ∇²H_k summed over the step's nonlinear nodes (each stage's
    evaluation of f and L, the point cost, and with optimised durations the
    products with h = T/N), every node's Hessian from the symbolic second
    derivatives (:func:`~mpdopt_cli.symbolic.compile.second_order_source`),
    so nothing is differenced.  The adjoint also gives λ_k and dJ/du_k.
    ``stage_data_real_seeded`` takes per-node seeds ∂/∂x_k of extra terms
    of J (hard constraints' node terms) into that adjoint.  The tests hold
    it to a reference from complex steps (ε = 1e-30, one complex RK4 step
    and its adjoint per column), compiled from the tests' own template
    beside this module (``tests/backends/reference_kernels.py``).
``riccati`` (:mod:`.riccati`, the same for every model)
    The backward recursion of the stagewise Newton step (Dunn & Bertsekas,
    JOTA 1989): the quadratic model Σ_k g_kᵀδu_k + ½ [δx; δu]ᵀ∇²H_k[δx; δu]
    on the linearised dynamics δx_{k+1} = A_k δx_k + B_k δu_k, δx_0 = 0,
    minimised by δu_k = k_k + K_k δx_k, with δ added to the controls'
    diagonal of ∇²H_k where the caller asks for a shift (the Hessian of J(U)
    + δI), on the controls not held at a bound.
``rollout``
    The nonlinear forward pass u_k = clip(ū_k + α k_k + K_k (x_k − x̄_k)),
    returning J of the new trajectory with the arithmetic of the sweep.

A phase that starts with a reset x⁺ = R(x⁻, t_s) makes the previous phase's
last step the map x⁺ = R(F_k(x_k, u_k), t_s): between the two phases' stage
kernels the horizon's kernels pass the adjoint back through R_xᵀ
(``reset_adjoint_{i}``), then compose that step's A_k, B_k with R_x (and
R_t on the durations), add λ⁺ᵀR_t to its duration terms and the reset's
curvature D_Fᵀ∇²(λ⁺ᵀR)D_F to its Hessian (``reset_compose_{i}``,
:data:`.stage_templates.RESET`); the step's own A_k, B_k are kept (``Apre``,
``Bpre``) for node terms at x⁻.  A model without resets gets none of this
code (its generated module does not change).
"""

from __future__ import annotations

import copy

import numpy as np

from ..cache import import_source
from ..symbolic.codegen import source_hash
from ..symbolic.compile import second_order_source
from ..backends.numba_backend import body_aliases, phase_bodies, residual_offsets, rk4_step
from .riccati import sized_riccati
from .stage_templates import congruence_source, real_source, reset_source
from ..backends.tableau import RK4
from ..backends.templates import render


def stage_data_source(model, name: str = "stage_data_real", phase_kernel: str = "stage_real"
                      ) -> str:
    """``{name}_seeded`` and ``{name}``: a per-phase stage kernel over all phases backwards.

    ``{phase_kernel}_{i}`` is called for every phase i (unrolled, like
    ``sweep``), the resets' kernels between phases.  The method's is
    ``stage_data_real`` over ``stage_real_i``; the tests build their
    complex-step reference with the same horizon.
    """
    P = len(model.phases)
    resets = reset_phases(model)
    # with resets, the steps that end a phase before one keep their own
    # tangents in Apre, Bpre (P, n_aug, n_aug) and (P, n_aug, m), row i for phase i
    pre = ", Apre, Bpre" if resets else ""
    data = []
    # seed (nodes, n): ∂/∂x of node terms of J at every node (rows as X),
    # entering the adjoint; the unseeded form passes zeros
    data += ['@njit(cache=True, error_model="numpy")',
             f"def {name}_seeded(X, U, p, T, offs, A, B, H, gu, g_aug, ts, seed{pre}):",
             "    lam = np.zeros(X.shape[1])"]
    if resets:
        data += ["    n = X.shape[1]", "    R = np.empty(n)", "    Rx = np.empty((n, n))",
                 "    Rt = np.empty(n)", "    lamp = np.empty(n)"]
    for i in range(P - 1, -1, -1):
        # the phase index as np.int64: a bare literal would make numba
        # compile the shared kernel once per index
        data += [f"    a, b = offs[{i}], offs[{i + 1}]",
                 f"    {phase_kernel}_{i}(X[a + {i}:b + {i + 1}], U[a:b], p, T, ts, lam, "
                 f"A[a:b], B[a:b], H[a:b], gu[a:b], g_aug[a:b], np.int64({i}), "
                 f"seed[a + {i}:b + {i + 1}])"]
        if i + 1 in resets:  # phase i's last step maps through phase i+1's reset
            data += [f"    tsw = ts" + "".join(f" + T[{j}]" for j in range(i + 1)),
                     f"    reset_compose_{i + 1}(X[b + {i}], U[b], p, tsw, b - 1, A, B, H, g_aug, "
                     f"Rx, Rt, lamp, Apre[{i}], Bpre[{i}])"]
        if i in resets:
            data += [f"    tsw = ts" + "".join(f" + T[{j}]" for j in range(i)),
                     f"    reset_adjoint_{i}(X[a + {i - 1}], U[a], p, tsw, lam, R, Rx, Rt, "
                     "lamp)"]
    data += ["    return lam", "", ""]
    if resets:
        data += ['@njit(cache=True, error_model="numpy")',
                 f"def {name}(X, U, p, T, offs, A, B, H, gu, g_aug, ts, Apre, Bpre):",
                 f"    return {name}_seeded(X, U, p, T, offs, A, B, H, gu, g_aug, ts, "
                 "np.zeros(X.shape), Apre, Bpre)", "", ""]
    else:
        data += ['@njit(cache=True, error_model="numpy")',
                 # ts, the absolute start time, last and optional: callers
                 # that predate it keep their signature
                 f"def {name}(X, U, p, T, offs, A, B, H, gu, g_aug, ts=0.0):",
                 f"    return {name}_seeded(X, U, p, T, offs, A, B, H, gu, g_aug, ts, "
                 "np.zeros(X.shape))", "", ""]
    return "\n".join(data)


def _horizon_source(model) -> str:
    """``stage_data_real`` and ``rollout`` over all phases (unrolled, like ``sweep``).

    The start state ``x0``, the start time ``ts`` (a float) and the step
    counts (``offs``) are run-time inputs: a restarted problem runs the same
    compiled code.
    """
    P = len(model.phases)
    r = residual_offsets(model)
    resets = reset_phases(model)
    roll = ['@njit(cache=True, error_model="numpy")',
            "def rollout(x0, ts, Ub, Xb, kff, Kfb, alpha, p, T, dT, offs, lo, hi, tw, Un, X, res):",
            "    n = X.shape[1]", "    m = Un.shape[1]", "    ub = np.empty((1, m))",
            "    xs = np.empty(n)", f"    ks = np.empty(({RK4.stages}, n))",
            "    J = 0.0", "    t0 = ts"]
    if resets:
        roll += ["    R = np.empty(n)", "    Rx = np.empty((n, n))", "    Rt = np.empty(n)"]
    for i in range(P):
        prev = "x0" if i == 0 else f"X[offs[{i}] + {i - 1}]"
        if i in resets:  # x⁺ = R(x⁻, t_s), as the sweep starts the phase
            roll += [f"    reset_{i}({prev}, Ub[offs[{i}]], p, t0, R, Rx, Rt)"]
            prev = "R"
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
            "        t = t0 + k * h",
            rk4_step(i, "node", 8, u="ub[0]"),
            f"    te = t0 + T[{i}]",
            f"    Phi = point_{i}(X[b + {i}], Un[b - 1], p, te, res[{r[i]}:{r[i + 1]}])",
            f"    J += q + Phi + tw * T[{i}]",
            "    t0 = te",
        ]
    roll.append("    return J")
    # n and m as literals of the rollout, as in the kernels
    rollout = render("\n".join(roll) + "\n", {"n": model.n, "m": model.m})
    return stage_data_source(model) + "\n\n\n" + rollout


def reset_phases(model) -> list[int]:
    """The phases that start with a reset (never the first: it starts at x0)."""
    return [i for i in range(1, len(model.phases)) if model.phases[i].reset is not None]


def module_source(model, sweep_module: str, n_dur: int = 0) -> str:
    """The generated module; ``sweep_module`` is the name of the sweep's module.

    ``n_dur`` (0, or P with the durations as states of the recursion) is a
    literal of the stage kernels, like n and m: one module per value.
    """
    P = len(model.phases)
    names = [f"{f}_{i}" for i in range(P)
             for f in ("forward", "rhs", "backward_ws", "jac", "point", "point_grad")]
    resets = reset_phases(model)
    names += [f"reset_{i}" for i in resets]
    header = ('"""Generated by mpdopt from a compiled model; safe to delete."""\n'
              "import math\nimport numpy\nimport numpy as np\n"
              "from mpdopt_cli.backends._numba_env import njit\n"
              f"from {sweep_module} import {', '.join(names)}\n")
    second, active = second_order_source(model)
    # (called by the stage kernels alone: no CPython wrapper)
    second = second.replace("def ", '@njit(cache=True, error_model="numpy", inner=True)\ndef ')
    # the Hessians' active blocks, as constants of the compiled code
    second += "".join(f"\nACT_{name.upper()} = np.array({idx!r}, dtype=np.int64)\n"
                      for name, idx in active.items())
    n, m = model.n, model.m  # literals of the kernels: loops of known length unroll
    # one kernel per phase body, aliased for the phases that repeat it (their
    # Hessians share the body's active blocks, so its congruences serve them)
    bodies = phase_bodies(model)
    own = sorted(set(bodies))
    congruences = "".join(congruence_source(name, len(active[name]), n + n_dur + m)
                          for j in own for name in (f"hess_{j}", f"point_hess_{j}"))
    congruences += body_aliases(["_congruence_hess", "_congruence_point_hess"], bodies)
    phases = "".join(real_source(j, n, m, n_dur) for j in own)
    phases += "\n" + body_aliases(["stage_real"], bodies)
    # per reset (each its own R and curvature; a handful of lines each)
    for i in resets:
        phases += congruence_source(f"reset_hess_{i}", len(active[f"reset_hess_{i}"]), n + n_dur + m)
        phases += reset_source(i, n, m, n_dur)
    return (header + "\n\n" + second + "\n" + congruences + phases + "\n\n"
            + _horizon_source(model))


def load_module(model, sweep_module, n_dur: int = 0):
    """Import (compile, or load from numba's cache) the stagewise module.

    Parameters
    ----------
    model : CompiledModel
    sweep_module : module
        The sweep's generated module (:func:`.numba_backend.load_module`).
    """
    source = module_source(model, sweep_module.__name__, n_dur)
    return import_source(f"mpdopt_ddp_{source_hash(source)}", source)[0]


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

    def __init__(self, model, sweep_module, durations: bool = False, *, x0=None,
                 t0: float = 0.0, steps=None) -> None:
        self.model = model
        self.n_dur = len(model.phases) if durations else 0
        self.time_weight = float(model.symbolic.time_weight)
        self._load(sweep_module)
        self._start(x0, t0, steps)
        self._warm()

    def _load(self, sweep_module) -> None:
        """The kernels: the model's generated module and the Riccati recursion of its size."""
        self.module = load_module(self.model, sweep_module, self.n_dur)
        self._riccati = sized_riccati(self.model.n + self.n_dur, self.model.m)

    def _start(self, x0, t0, steps) -> None:
        """Set the start state, start time and step counts; size the buffers."""
        model = self.model
        steps = [ph.steps for ph in model.phases] if steps is None else list(steps)
        self.offs = np.concatenate([[0], np.cumsum(steps)]).astype(np.int64)
        K, P, n, m = int(self.offs[-1]), len(steps), model.n, model.m
        n_aug = n + self.n_dur
        self.A = np.zeros((K, n_aug, n_aug))
        self.A[:, n:, n:] = np.eye(self.n_dur)  # dT/dt = 0
        self.B = np.zeros((K, n_aug, m))
        self.H = np.zeros((K, n_aug + m, n_aug + m))
        self.gu = np.zeros((K, m))
        self.g_aug = np.zeros((K, n_aug))  # the stage terms ∂H_k/∂T (0 on x)
        self.kff = np.zeros((K, m))
        self.Kfb = np.zeros((K, m, n_aug))
        self.S0 = np.zeros((n_aug, n_aug))
        self.s0 = np.zeros(n_aug)
        self.res = np.zeros(residual_offsets(model)[-1])
        #: Per phase, its last step's tangents before the next phase's reset
        #: (A and B hold them composed with R_x); None without resets.
        self.Apre = self.Bpre = None
        if reset_phases(model):
            self.Apre = np.zeros((P, n_aug, n_aug))
            self.Bpre = np.zeros((P, n_aug, m))
        self.nodes = K + P
        self.x0 = np.ascontiguousarray(model.x0 if x0 is None else x0, dtype=float)
        #: Absolute start time of the horizon, seconds.
        self.t0 = float(t0)

    def restarted(self, x0=None, t0: float = 0.0, steps=None) -> "Stagewise":
        """The same compiled kernels from another start state, start time and step counts.

        Nothing is generated or compiled (every one of them is a run-time
        input of the kernels); only the buffers are new.
        """
        new = copy.copy(self)
        new._start(x0, t0, steps)
        return new

    def gains(self) -> list[np.ndarray]:
        """The feedback gains K_k on the model's states, per phase, each (N_i, m, n).

        Copies of the last :meth:`riccati`'s (u = ū + K (x − x̄) at step k).
        """
        n = self.model.n
        return [self.Kfb[self.offs[i]:self.offs[i + 1], :, :n].copy()
                for i in range(len(self.offs) - 1)]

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

    def data(self, U, X, T, p, seed=None):
        """Fill A, B, ∇²H and the duration terms along the nominal (U, X).

        Parameters
        ----------
        seed : ndarray, shape (nodes, n), optional
            ∂/∂x of extra terms of J at every node (rows as ``X``): they enter
            the adjoint, so dJ/dU and the λᵀ∇²F part of every ∇²H include
            them (their own second derivatives are the caller's to add).

        Returns
        -------
        ndarray, shape (K, m)
            dJ/dU.  ``g_aug[:, n:].sum(0)`` is then dJ/dT less the time weight.
        """
        pre = () if self.Apre is None else (self.Apre, self.Bpre)
        # the seeded kernel with zeros where no seed is given: what
        # stage_data_real computes, without compiling that wrapper as well
        seed = (np.zeros((self.nodes, self.model.n)) if seed is None
                else np.ascontiguousarray(seed, float))
        self.module.stage_data_real_seeded(X, U, p, T, self.offs, self.A, self.B, self.H,
                                           self.gu, self.g_aug, self.t0, seed, *pre)
        return self.gu

    def last_step(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """∂x_N/∂(x, T) and ∂x_N/∂u of phase i's last step, x_N its own end node.

        Where the next phase starts with a reset, A and B hold the step
        composed with it (the map to the next phase's start); these are the
        step's own, for terms at the end node x⁻ (after :meth:`data`).
        """
        if self.Apre is not None and i + 1 in reset_phases(self.model):
            return self.Apre[i], self.Bpre[i]
        b = int(self.offs[i + 1]) - 1
        return self.A[b], self.B[b]

    def riccati(self, U, delta, lo, hi):
        """The gains k, K with J(U)'s Hessian shifted by δI; (ok, d1, d2), see ``riccati``.

        Also leaves the model's value at the start, ½ δξᵀ S0 δξ + s0ᵀ δξ over
        the augmented start state ξ = (x, T), in ``S0`` and ``s0``.
        """
        return self._riccati(self.A, self.B, self.H, self.gu, self.g_aug, float(delta), U, lo, hi,
                       self.kff, self.Kfb, self.S0, self.s0)

    def rollout(self, U, X, alpha, T, p, lo, hi, U_new, X_new, dT=None) -> float:
        """J of the feedback rollout of step ``alpha``, into ``U_new`` and ``X_new``.

        ``T`` are the durations to integrate with; ``dT`` their change from the
        nominal, fed back through the gains' duration columns.
        """
        dT = np.zeros(len(T)) if dT is None else np.ascontiguousarray(dT, float)
        return self.module.rollout(self.x0, self.t0, U, X, self.kff, self.Kfb, float(alpha), p,
                                   np.ascontiguousarray(T, float), dT, self.offs, lo, hi,
                                   self.time_weight, U_new, X_new, self.res)
