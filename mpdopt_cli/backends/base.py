"""The backend contract: one forward sweep and one discrete adjoint sweep.

A backend evaluates the discrete problem of section 2 of the contract,

    J(U, T) = q(t_P) + Σ_i Φ_i + time_weight · Σ_i T_i,

for the controls (or control rates) U_i of every phase, held constant on each
of the phase's steps, and the phase durations T_i (step h_i = T_i / N_i), and
its exact gradient with respect to both: the adjoint of the RK4 map itself,
stage by stage, so the gradient is that of the J the optimiser sees.

A phase with a reset (``CompiledPhase.reset``, section 7) starts at
R_i(x⁻, t_s) of the previous phase's end state x⁻ at the switch time t_s
instead of at x⁻; the adjoint passes the switch through R_xᵀ and R_t's
term moves with every earlier duration.

Optimisers never see a backend directly; :class:`~mpdopt_cli.backends.layout.Layout`
packs U and the optimised durations into one decision vector.
"""

from __future__ import annotations

import copy
import math
from contextlib import AbstractContextManager, nullcontext
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..symbolic.compile import CompiledModel

@dataclass
class Evaluation:
    """What one sweep returns.

    Attributes
    ----------
    cost : float
        J (inf when the trajectory is not finite).
    grad_u : list of ndarray, each (N_i, m)
        dJ/dU_i, or None when no gradient was asked for.
    grad_T : ndarray, shape (P,)
        dJ/dT_i (every phase, optimised or not), or None.
    states : list of ndarray, each (N_i + 1, n)
        The model's states at the nodes of each phase.
    running, point : ndarray, shape (P,)
        Running cost accumulated in each phase, and Φ_i.
    residuals : list of ndarray
        The point constraint f_Ti of each phase (length 0 without one).
    failure : dict or None
        ``{"phase": name, "time": t}`` where the state first stopped being
        finite.
    """

    cost: float
    states: list[np.ndarray]
    running: np.ndarray
    point: np.ndarray
    residuals: list[np.ndarray]
    grad_u: list[np.ndarray] | None = None
    grad_T: np.ndarray | None = None
    failure: dict | None = None


@dataclass
class NodeTerms:
    """Extra terms of J that depend on the node states, evaluated by a hook between the forward and adjoint sweeps.

    Attributes
    ----------
    cost : float or complex
        Added to J (:attr:`Evaluation.cost`).
    dx : list of ndarray, each (N_i + 1, n)
        ∂cost/∂x_{i,k} at every node k = 0..N_i of phase i.
    du : list of ndarray, each (N_i, m)
        Explicit ∂cost/∂U_{i,k} (the hook folds the last node's use of
        U_{i,N_i-1} into row N_i - 1 itself).
    dt : list of ndarray, each (N_i + 1,), or None
        Explicit ∂cost/∂t at the node times, or None.
    """

    cost: float | complex
    dx: list[np.ndarray]
    du: list[np.ndarray]
    dt: list[np.ndarray] | None = None


#: ``hook(states, controls, times, p) -> NodeTerms``: states[i] (N_i + 1, n) the
#: model's node states, controls[i] (N_i, m) the model's inputs, times[i]
#: (N_i + 1,) absolute node times, p the parameter vector in use.  Arrays may
#: be complex (complex step): a hook must be complex-safe.
NodeHook = Callable[[list[np.ndarray], list[np.ndarray], list[np.ndarray], np.ndarray], NodeTerms]


def node_time_grid(t_start, T, N: int):
    """Node times of one phase, t_start + k T/N, k = 0..N, the last exactly t_start + T.

    ``t_start`` and ``T`` may be complex (the complex step through the node
    times) or carry a leading batch axis (shape (B,): the result is (N + 1, B)).
    """
    k = np.arange(N + 1).reshape((N + 1,) + (1,) * np.ndim(T))
    t = t_start + k * (T / N)
    t[-1] = t_start + T
    return t


def node_seeds(terms: NodeTerms, steps: list[int], n: int, m: int):
    """Check a hook's answer against the sizes of the sweep; the arrays as given.

    Returns
    -------
    dx, du, dt : lists of ndarray
        dt filled with zeros where the hook gave None.
    """
    P = len(steps)
    dx, du = list(terms.dx), list(terms.du)
    dt = [np.zeros(N + 1) for N in steps] if terms.dt is None else list(terms.dt)
    if not (len(dx) == len(du) == len(dt) == P):
        raise ValueError(f"node terms: expected {P} phases of dx, du and dt")
    for i, N in enumerate(steps):
        dx[i], du[i], dt[i] = np.asarray(dx[i]), np.asarray(du[i]), np.asarray(dt[i])
        if dx[i].shape != (N + 1, n) or du[i].shape != (N, m) or dt[i].shape != (N + 1,):
            raise ValueError(
                f"node terms of phase {i}: dx {dx[i].shape}, du {du[i].shape}, dt {dt[i].shape}; "
                f"expected {(N + 1, n)}, {(N, m)}, {(N + 1,)}")
    return dx, du, dt


def node_time_adjoints(dt: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The node-time seeds as adjoints of each phase's step h_i and start time.

    t_{i,k} = t_start,i + k h_i: Σ_k k ∂c/∂t_{i,k} on h_i, Σ_k ∂c/∂t_{i,k}
    on t_start,i (what :func:`duration_gradient` takes as ``hbar``, ``sbar``).
    """
    hb = np.array([np.arange(len(d)) @ d for d in dt])
    sb = np.array([d.sum() for d in dt])
    return hb, sb


class Backend(ABC):
    """Forward and adjoint sweeps of one compiled model.

    Everything a backend provides is declared here, with the value a backend
    that lacks it has: callers read these attributes, they never probe for
    them.  An implementation must

    * call ``Backend.__init__`` (which sets :attr:`model`, :attr:`x0`,
      :attr:`t0`, :attr:`steps` and :attr:`shared`),
    * implement :meth:`evaluate`, in complex arithmetic too when it sets
      :attr:`complex_ok`,
    * override :meth:`_resized` when it holds buffers sized by the steps,
    * and set, or override, whichever of the optional parts below it has
      (:attr:`cost_and_gradient`, :meth:`stagewise`, :attr:`module`,
      :attr:`cold`, :meth:`member`, a faster :meth:`cost`).

    Parameters
    ----------
    model : CompiledModel
    """

    #: Name used by ``--backend``.
    name: str = "base"

    #: Whether :meth:`evaluate` runs in complex arithmetic when given complex
    #: inputs (the complex step of ``Layout.hessp``); where it does not, the
    #: numpy reference runs the complex sweeps instead.
    complex_ok: bool = False

    #: ``cost_and_gradient(controls, durations, p=None, *, durations_gradient=True)
    #: -> (J, dJ/dU (K, m), dJ/dT (P,))`` in float64, ``(inf, None, None)``
    #: where the trajectory is not finite: J and its gradient and nothing else
    #: (no states or residuals copied out), for the optimisers' hot path.
    #: A backend that has it also takes all phases' inputs as one (K, m)
    #: array in it and in :meth:`cost`.  None: no such path (``Layout``
    #: then evaluates through :meth:`evaluate`).
    cost_and_gradient: Callable | None = None

    #: The generated module of compiled kernels (its ``sweep`` and per-phase
    #: functions), which the ddp method's kernels build on; None for a
    #: backend that generates no code.
    module: object | None = None

    #: Whether building this backend generated new code (True) or loaded
    #: cached code (False); None for a backend that compiles nothing per
    #: model.  Shown by ``mpdopt solve``.
    cold: bool | None = None

    #: Seconds spent building this backend (code generation, compilation or
    #: the cache load, the first call's machine code); 0 where nothing is built.
    compile_time: float = 0.0

    #: The compiled model the sweeps evaluate.
    model: CompiledModel
    #: Start state of the sweeps (the model's state, smoothed controls included).
    x0: np.ndarray
    #: Absolute time of the horizon's start, seconds (every ``t`` is t0 + time since it).
    t0: float
    #: Steps N_i of every phase.
    steps: list[int]
    #: Compiled companions of this backend (e.g. the ddp method's kernels,
    #: keyed by what they are), shared with every :meth:`restarted` copy,
    #: which reuses them.
    shared: dict

    def __init__(self, model: CompiledModel) -> None:
        self.model = model
        self.x0 = np.array(model.x0, float)
        self.t0 = 0.0
        self.steps = [int(ph.steps) for ph in model.phases]
        self.shared = {}

    def member(self) -> AbstractContextManager:
        """Context in which the calling thread's solve runs its evaluations.

        A backend that batches the sweeps of several solves (the lock-step
        backend) counts the solve in its batch while the block runs; for
        every other backend it does nothing.
        """
        return nullcontext(self)

    def stagewise(self, durations: bool = False, *, x0=None, t0: float = 0.0, steps=None):
        """The ddp method's stage kernels of this model, for a start and grid.

        What the method consumes (:mod:`mpdopt_cli.ddp.method`): the
        stage data (A, B, the stage Hessians, dJ/dU), the Riccati pass and
        the feedback rollout, as a
        :class:`~mpdopt_cli.ddp.kernels.Stagewise`.  By default
        the model's compiled kernels, generated and compiled (or loaded from
        the cache) from :attr:`module` (generated here too where the backend
        has none); a backend that runs them another way overrides it (the
        tape's interpreted kernels).  Called once per backend; restarted
        copies share the result through :attr:`shared`.

        Parameters
        ----------
        durations : bool
            Whether the phase durations are states of the recursion
            (optimised durations).
        x0, t0, steps
            The start state, start time (s) and step counts of the kernels.
        """
        from .numba_backend import load_module
        from ..ddp.kernels import Stagewise

        sweep = self.module if self.module is not None else load_module(self.model)[0]
        return Stagewise(self.model, sweep, durations=durations, x0=x0, t0=t0, steps=steps)

    def restarted(self, x0=None, t0: float = 0.0, steps=None) -> "Backend":
        """A backend over the same compiled model and code that starts elsewhere.

        Parameters
        ----------
        x0 : array_like, shape (n,), optional
            Start state (the model's state); default the model's.
        t0 : float
            Absolute start time, seconds.
        steps : list of int, optional
            Steps of every phase (>= 1); default the model's.

        Returns
        -------
        Backend
            A shallow copy sharing the model and every compiled kernel, with
            its own sizes and buffers (:meth:`_resized`).
        """
        model = self.model
        x = np.array(model.x0 if x0 is None else x0, float)
        if x.shape != (model.n,) or not np.isfinite(x).all():
            raise ValueError(f"x0 must be {model.n} finite numbers (the model's state), "
                             f"got shape {x.shape}")
        t0 = float(t0)
        if not math.isfinite(t0):
            raise ValueError(f"t0 must be finite, got {t0}")
        if steps is None:
            steps = [int(ph.steps) for ph in model.phases]
        steps = [int(N) for N in steps]
        if len(steps) != len(model.phases) or min(steps) < 1:
            raise ValueError(f"steps must be {len(model.phases)} integers >= 1, got {steps}")
        new = copy.copy(self)
        new.x0, new.t0, new.steps = x, t0, steps
        new._resized()
        return new

    def _resized(self) -> None:
        """Rebuild what depends on x0, t0 or the step counts (after :meth:`restarted`)."""

    @abstractmethod
    def evaluate(self, controls: list[np.ndarray], durations: np.ndarray,
                 p: np.ndarray | None = None, *, gradient: bool = True,
                 node_terms: NodeHook | None = None) -> Evaluation:
        """Run the sweep(s).

        Parameters
        ----------
        controls : list of ndarray, each (N_i, m)
            Inputs of every step of every phase (the model's inputs: control
            rates with smoothing on).
        durations : ndarray, shape (P,)
            Phase durations T_i, seconds.
        p : ndarray, optional
            Parameter values; default the model's.
        gradient : bool
            Also run the adjoint sweep.
        node_terms : NodeHook, optional
            Extra terms of J at the nodes (:class:`NodeTerms`), evaluated
            between the sweeps: J includes their cost and the gradient their
            derivatives (the dx seeds enter the adjoint at every node).
        """

    def cost(self, controls: list[np.ndarray], durations: np.ndarray,
             p: np.ndarray | None = None, node_terms: NodeHook | None = None) -> float:
        """J alone (inf when the trajectory is not finite); backends may do it faster."""
        cost = self.evaluate(controls, durations, p, gradient=False, node_terms=node_terms).cost
        return float(cost) if np.isfinite(cost) else np.inf

    def node_times(self, durations: np.ndarray) -> list[np.ndarray]:
        """Node times of every phase, t0 + t_{i-1} + k h_i, k = 0..N_i (seconds, absolute)."""
        out, t0 = [], self.t0
        for N, T in zip(self.steps, durations):
            out.append(node_time_grid(t0, T, N))
            t0 = t0 + T
        return out


def failure_point(states: np.ndarray, t_start: float, h: float, name: str) -> dict:
    """Where a phase's trajectory first stops being finite."""
    bad = ~np.isfinite(states).all(axis=-1)
    k = int(np.argmax(bad))
    return {"phase": name, "time": float(t_start + k * h), "node": k}


def packed_evaluation(model, X, offs, res_offs, steps, t0: float, T, cost,
                      out, res, gU, gradient: bool, dtype) -> Evaluation:
    """The :class:`Evaluation` of a sweep whose results lie in packed buffers.

    The layout the compiled and the tape backends share: ``X`` the node
    states of every phase one after the other (a switch node in both
    phases), ``out`` the P running costs, the P point costs and dJ/dT,
    ``res`` the point residuals at ``res_offs``, ``gU`` dJ/dU at step
    offsets ``offs``.  A trajectory that is not finite names its first
    phase and time (:func:`failure_point`) and gives J = inf.  ``cost``
    includes the node terms' cost where a node hook ran.
    """
    P = len(model.phases)
    states = [X[offs[i] + i:offs[i + 1] + i + 1].copy() for i in range(P)]
    failure = None
    if not np.isfinite(X[:offs[-1] + P]).all():
        for i, ph in enumerate(model.phases):
            if not np.isfinite(states[i]).all():
                failure = failure_point(states[i].real, t0,
                                        float(np.real(T[i])) / steps[i], ph.name)
                break
            t0 += float(np.real(T[i]))
    if failure is not None or not np.isfinite(cost):
        cost = np.inf  # a state that blew up is never a finite J, whatever L sees
    elif np.dtype(dtype).kind != "c":
        cost = float(cost)
    ev = Evaluation(cost=cost, states=states, running=out[:P].copy(),
                    point=out[P:2 * P].copy(),
                    residuals=[res[res_offs[i]:res_offs[i + 1]].copy() for i in range(P)],
                    failure=failure)
    if gradient and np.isfinite(cost):
        ev.grad_u = [gU[offs[i]:offs[i + 1]].copy() for i in range(P)]
        ev.grad_T = out[2 * P:].copy()
    return ev


def duration_gradient(hbar: np.ndarray, sbar: np.ndarray, ebar: np.ndarray,
                      steps: np.ndarray, time_weight: float) -> np.ndarray:
    """dJ/dT_i from the adjoints of each phase's step, start time and end time.

    With t_start,i = Σ_{j<i} T_j, h_i = T_i / N_i and t_end,i = t_start,i + T_i,
    T_j moves h_j, the end of phase j, and the start (and end) of every later
    phase.

    Parameters
    ----------
    hbar, sbar, ebar : ndarray, shape (..., P)
        Adjoints of h_i, of phase i's start time (its stage times) and of its
        end time (the point cost's time).
    steps : ndarray, shape (P,)
        N_i.
    time_weight : float
        Cost per second of horizon.
    """
    start = sbar + ebar  # everything that moves with phase i's start time
    later = np.cumsum(start[..., ::-1], axis=-1)[..., ::-1]           # Σ_{i >= j}
    after = np.concatenate([later[..., 1:], np.zeros_like(later[..., :1])], axis=-1)
    return hbar / steps + ebar + after + time_weight
