"""Stagewise Newton with feedback rollouts (``method = "ddp"``).

Single shooting with the structure of the problem kept: each iteration

1. linearises every RK4 step and takes the exact Hessian of every step's
   Hamiltonian along the current trajectory (one RK4 step, its adjoint and
   the symbolic second derivatives of the phase functions,
   :mod:`mpdopt_cli.ddp.kernels`);
2. runs the Riccati recursion of the stagewise Newton step (Dunn &
   Bertsekas 1989) on the controls not held at a bound, with the Hessian of
   J(U) shifted by δI where the model is not convex (δ on the controls'
   block of every step's Hessian; Ipopt's inertia correction: the smallest
   δ of its schedule for which every Q_uu is positive definite, i.e. the
   reduced Hessian is);
3. rolls the step out through the nonlinear dynamics with the recursion's
   feedback, u_k = clip(ū_k + α k_k + K_k (x_k − x̄_k)), trying α = 1, ½, ¼…
   until J falls by at least ``c1`` of the model's prediction (Jacobson &
   Mayne's DDP forward pass);
4. when no α gives that decrease, raises δ (shorter, more gradient-like
   steps) and tries again.

Near the optimum with δ = 0 and α = 1 this is Newton's method on J(U) (the
feedback only changes the path by O(|δu|²)): quadratic convergence, at
O(N (n + m)³) per iteration.  The feedback keeps far-off steps on the
nonlinear trajectory, which is what lets it cross a swing-up in tens of
iterations where the same Newton direction along a straight line in U stalls.

Hard constraints (``Layout.node_terms``, the augmented Lagrangian's terms
at the nodes, :mod:`mpdopt_cli.constraints`) are part of J here as in every
method: their gradient seeds the stage kernels' adjoint, so the λᵀ∇²F part of
every stage Hessian includes them, and their own second derivatives (ρ c_v
c_vᵀ where active, plus the multiplier estimate times ∇²g) are added to the
stage of their node, the last node's through the step map as the point
cost's are (:class:`_NodeTerms`): the Newton step is that of the augmented J.
The outer loop (multiplier and penalty updates) calls this method as its
inner solve, with its inner tolerance as ``gtol``.  With optimised durations
a node term also depends on T through its node time t_{i,k} = t_start,i +
k T_i/N_i: its Hessian over (x, u, t) is mapped onto the stage's (x, T, u)
and its ∂ψ/∂t joins the duration terms.  A guard is such a term (its g = 0
at the phase's last node, g ≥ 0 along it, the phase's duration a decision).

A reset x⁺ = R(x⁻, t_s) at a phase's start is part of the previous phase's
last step map, x⁺ = R(F(x, u), t_s(T)): the recursion carries the value's
quadratic model through R_x (and R_t on the durations), the step's Hessian
gains the reset's curvature λ⁺ᵀ∇²R (exact symbolic second derivatives,
:func:`~mpdopt_cli.symbolic.compile.reset_hessian_outputs`), and the
rollout applies the reset as the sweep does.

Optimised durations are states of the recursion: constant along the
horizon, free at its start, so that the Newton step moves them together with
the controls (dx_{k+1}/dT from the same kernel).  Where the model is not
convex in the durations alone (the reduced Hessian M of the value at the
start, over z), M gets its own shift δ_T I on the same schedule, with its own
memory: a shift of every step's Hessian would damp the controls' step as
well (and by N δ on the durations).  With a fixed horizon
the step is taken in the layout's duration variables z through the exact
projection T = P(z) (locally affine: dT/dz on the durations that share the
horizon's multiplier, :meth:`Layout.sharing`, and the step no longer than the
projection's first kink along it) and the consistency term's Gauss-Newton
Hessian.  The inputs must be the decision variables (the method does not
take the node values of bounded smoothed controls).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np

from .riccati import shifted_newton_step
from ..optimize.base import Accepted, Box, Method, State

#: Step lengths of the forward pass.
ALPHAS = tuple(0.5 ** j for j in range(12))


@dataclass(frozen=True)
class InertiaSchedule:
    """The shifts δ tried until a Newton model is positive definite.

    Ipopt's inertia correction (Wächter & Biegler 2006, §3.1, with its
    defaults): δ = 0 first; then ``first`` when no step needed a shift yet,
    else the last shift divided by ``memory`` (at least ``least``); then
    ×``first_growth`` while no step needed a shift yet, else ×``growth``,
    until the model is positive definite or δ passes ``most``.  The
    controls' shift (:meth:`StagewiseNewton.step`) and the durations' own
    (:meth:`_Durations.step`) follow it, each with its own memory.
    """

    first: float = 1e-4
    least: float = 1e-20
    most: float = 1e40
    first_growth: float = 100.0
    growth: float = 8.0
    memory: float = 3.0

    def constants(self) -> tuple[float, float, float, float, float, float]:
        """The fields in order, as :func:`~mpdopt_cli.ddp.riccati.shifted_newton_step` takes them."""
        return (self.first, self.least, self.most, self.first_growth, self.growth, self.memory)

    def after(self, delta: float, last: float) -> float:
        """The δ to try after ``delta`` failed; ``last`` the last shift a step needed (0: none)."""
        if delta == 0.0:
            return self.first if last == 0.0 else max(self.least, last / self.memory)
        return delta * (self.first_growth if last == 0.0 else self.growth)


#: The one inertia schedule of the method.
INERTIA = InertiaSchedule()


def applicable(layout) -> str | None:
    """Why ``ddp`` cannot run on this layout, or None when it can."""
    if layout.node_controls:
        return "it works on the model's inputs, and bounded smoothed controls are node values"
    if layout.m == 0:
        return "the problem has no controls"
    terms = layout.node_terms
    if terms is not None:
        if not callable(getattr(terms, "hessian", None)):
            return "its node terms have no second derivatives"
    return None


class _NodeTerms:
    """The layout's node terms (hard constraints) on the stagewise kernels' arrays.

    Their cost is added to every rollout's J, their first derivatives enter
    the stage kernels' adjoint (so dJ/dU and the λᵀ∇²F part of every stage
    Hessian include them) and their second derivatives at node k are added
    to step k's Hessian; at a phase's last node, a function of
    x_N = F(x_{N-1}, u_{N-1}) and u_{N-1} like the point cost, as
    Dᵀ ∇²ψ D with D = ∂(x_N, u_{N-1})/∂(x_{N-1}, u_{N-1}).  The Newton model
    is then that of the augmented J, exactly.
    """

    def __init__(self, layout, kern) -> None:
        self.hook = layout.node_terms
        self.layout = layout
        self.kern = kern
        self.offs = [int(o) for o in kern.offs]

    def split(self, X, U, T):
        P = len(self.offs) - 1
        states = [X[self.offs[i] + i:self.offs[i + 1] + i + 1] for i in range(P)]
        controls = [U[self.offs[i]:self.offs[i + 1]] for i in range(P)]
        return states, controls, self.layout.backend.node_times(T)

    def cost(self, X, U, T, p) -> float:
        """Σ ψ along a rollout (NaN where the rollout is not finite)."""
        if not np.isfinite(X).all():
            return np.nan
        with np.errstate(all="ignore"):
            return float(np.real(self.hook(*self.split(X, U, T), p).cost))

    def data(self, U, X, T, p):
        """The kernels' stage data with the node terms: dJ/dU of the augmented J."""
        kern = self.kern
        parts = self.split(X, U, T)
        with np.errstate(all="ignore"):
            terms = self.hook(*parts, p)
            hess = None if kern.n_dur else self.hook.hessian(*parts, p)
        seed = np.zeros((kern.nodes, X.shape[1]))
        for i, dx in enumerate(terms.dx):
            seed[self.offs[i] + i:self.offs[i + 1] + i + 1] = np.real(dx)
        gu = kern.data(U, X, T, p, seed)
        gu += np.real(np.concatenate(terms.du, axis=0))
        n, m = X.shape[1], U.shape[1]
        if kern.n_dur:
            self._with_durations(terms, parts, p, n, m)
            return gu
        D = np.zeros((n + m, n + m))
        D[n:, n:] = np.eye(m)
        for i, Hn in enumerate(hess):
            a, b = self.offs[i], self.offs[i + 1]
            kern.H[a:b] += Hn[:-1]  # nodes k < N: over (x_k, u_k), the stage's own variables
            Ab, Bb = kern.last_step(i)  # the step's own map (before a reset)
            D[:n, :n], D[:n, n:] = Ab[:n, :n], Bb[:n]
            kern.H[b - 1] += D.T @ Hn[-1] @ D
        return gu

    def _with_durations(self, terms, parts, p, n, m) -> None:
        """The node terms' second derivatives and time terms with the durations as states.

        Node k of phase i sits at t_{i,k} = t_start,i + k T_i/N_i, so a term
        there is a function of (x_k, u, t_k(T)), with dt_k/dT_j = 1 for the
        phases j < i before it and k/N_i for its own: over the stage's
        variables (x, T, u) its Hessian is Dᵀ ∇²ψ D with D = ∂(x, u, t)/∂(x,
        T, u) (at the last node through the step's map, as without
        durations), and ∂ψ/∂t_k dt_k/dT joins the stages' duration terms
        (T is the same at every stage, so the step that takes it does not
        matter; the last one of the phase here).
        """
        kern = self.kern
        n_dur = kern.n_dur
        n_aug = n + n_dur
        nq = n + m + 1
        with np.errstate(all="ignore"):
            hess = self.hook.hessian(*parts, p, time=True)
        dts = terms.dt if terms.dt is not None else [None] * len(hess)
        for i, Hn in enumerate(hess):
            a, b = self.offs[i], self.offs[i + 1]
            N = b - a
            c = np.zeros((N + 1, n_dur))  # dt_{i,k}/dT_j
            c[:, :i] = 1.0
            c[:, i] = np.arange(N + 1) / N
            D = np.zeros((N, nq, n_aug + m))
            D[:, np.arange(n), np.arange(n)] = 1.0
            D[:, n + np.arange(m), n_aug + np.arange(m)] = 1.0
            D[:, n + m, n:n_aug] = c[:N]
            kern.H[a:b] += np.einsum("kqa,kqr,krb->kab", D, Hn[:-1], D)
            Ab, Bb = kern.last_step(i)  # the step's own map (before a reset)
            DN = np.zeros((nq, n_aug + m))
            DN[:n, :n_aug], DN[:n, n_aug:] = Ab[:n], Bb[:n]
            DN[n:n + m, n_aug:] = np.eye(m)
            DN[n + m, n:n_aug] = c[N]
            kern.H[b - 1] += DN.T @ Hn[-1] @ DN
            if dts[i] is not None:
                kern.g_aug[b - 1, n:] += np.real(np.asarray(dts[i])) @ c


#: The stagewise kernels of every layout they were built for (see :func:`stagewise_for`).
_KERNELS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def stagewise_for(layout):
    """The stagewise kernels of the layout's model, from the layout's start.

    Built (code generated, compiled or loaded) once per backend and its
    :meth:`~mpdopt_cli.backends.base.Backend.restarted` copies (kept in the
    backend's ``shared`` companions); a layout from
    :meth:`~mpdopt_cli.backends.layout.Layout.restart` gets the same
    kernels with its own start state, start time and step counts.  Each
    layout keeps its own (their buffers are the method's state) for as long
    as it lives.
    """
    kernels = _KERNELS.get(layout)
    if kernels is None:
        kernels = _KERNELS[layout] = _kernels(layout)
    return kernels


def _kernels(layout):
    """New stagewise kernels for ``layout`` (see :func:`stagewise_for`)."""
    backend = layout.backend
    durations = bool(layout.optimised_phases)
    key = ("stagewise", durations)
    base = backend.shared.get(key)
    if base is not None:
        return base.restarted(backend.x0, float(backend.t0), layout.steps)
    # what the method consumes, built by the backend from its model
    # (Backend.stagewise: compiled kernels, or the tape's interpreted ones)
    kernels = backend.stagewise(durations, x0=backend.x0, t0=float(backend.t0),
                                steps=layout.steps)
    backend.shared[key] = kernels
    return kernels


class _Durations:
    """The optimised durations' part of the step: z → T, its Jacobian, the penalty."""

    def __init__(self, layout, bounds) -> None:
        self.layout = layout
        self.nz = len(layout.optimised_phases)
        nc = layout.n_controls
        self.lo = np.full(self.nz, -np.inf) if bounds is None else np.asarray(bounds[0])[nc:]
        self.hi = np.full(self.nz, np.inf) if bounds is None else np.asarray(bounds[1])[nc:]
        self._w = np.zeros(layout.size)
        #: The last shift of the durations' reduced Hessian (0: none yet).
        self.delta_last = 0.0
        #: The durations that move with z at the last :meth:`jacobian` (horizon only).
        self.sharing = None

    def _full(self, z):
        self._w[self.layout.n_controls:] = z
        return self._w

    def T(self, z) -> np.ndarray:
        """All P durations for duration variables z, seconds."""
        return self.layout.durations_of(np.asarray(z, float))

    def penalty(self, z) -> tuple[float, np.ndarray]:
        """The consistency term (0 without a horizon) and its gradient in z."""
        if self.layout.horizon is None:
            return 0.0, np.zeros(self.nz)
        pen, g = self.layout.objective.consistency(self._full(z))
        return pen, np.asarray(g[self.layout.n_controls:], float)

    def jacobian(self, z, gT) -> np.ndarray:
        """dT/dz, shape (P, nz): a selection, or the projection's (locally affine).

        ``gT`` is dJ/dT of all P durations: where a duration touches its
        bound, whether it moves with z depends on the side descent sees
        (:meth:`Layout.sharing`).
        """
        lay = self.layout
        J = np.zeros((len(lay.steps), self.nz))
        Jz = np.eye(self.nz)
        if lay.horizon is not None:
            free = lay.sharing(z, np.asarray(gT)[lay.optimised_phases])
            self.sharing = free
            Jz = np.zeros((self.nz, self.nz))
            idx = np.flatnonzero(free)
            if idx.size:
                Jz[np.ix_(idx, idx)] = np.eye(idx.size) - 1.0 / idx.size
        J[lay.optimised_phases, :] = Jz
        return J

    def reach(self, z, dz) -> float:
        """How far along dz (as a fraction, at most 1) P stays affine.

        The step's model takes dT/dz of :meth:`jacobian` as constant; past the
        projection's first breakpoint along dz (a free duration reaching a
        bound, a clamped one leaving it) it no longer is, and the predicted
        decrease would not hold however short the rollout.
        """
        lay = self.layout
        free = getattr(self, "sharing", None)
        if lay.horizon is None or free is None or not free.any() or not dz.any():
            return 1.0
        T, _ = lay.project(z)
        total, lo, hi = lay.projection.share
        lo = np.broadcast_to(lo, z.shape)
        hi = np.broadcast_to(hi, z.shape)
        tau = float(np.mean(z[free] - T[free]))
        s = z - tau
        slack = 1e-12 * max(1.0, total)
        # a motion below the slack over the whole step (round-off of dz, as
        # where every duration is held and dT/dz = 0) reaches no breakpoint
        v = dz - dz[free].mean()
        v = np.where(np.abs(v) <= slack, 0.0, v)
        at_lo = ~free & (T <= lo + slack)
        at_hi = ~free & (T >= hi - slack)
        t = np.full(z.shape, np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            down, up = (lo - s) / v, (hi - s) / v
        t = np.where(free & (v < 0), down, t)
        t = np.where(free & (v > 0), up, t)
        t = np.where(at_lo & (v > 0), down, t)
        t = np.where(at_hi & (v < 0), up, t)
        return float(min(1.0, max(0.0, np.min(t))))

    def penalty_hessian(self, z) -> np.ndarray:
        """The consistency term's Gauss-Newton Hessian μ(I − J_P)ᵀ(I − J_P)."""
        lay = self.layout
        if lay.horizon is None:
            return np.zeros((self.nz, self.nz))
        _, free = lay.project(z)
        cols = [lay.projection.off_manifold(lay.projection.off_manifold(e, free), free) for e in np.eye(self.nz)]
        return lay.projection.CONSISTENCY * np.array(cols).T

    def step(self, kern, z, J, gpen, n):
        """Newton step δz from the recursion's start value.

        ``J`` is :meth:`jacobian` at z, ``gpen`` the penalty's gradient there.
        Where the reduced Hessian M is not positive definite it is shifted by
        δ_T I, δ_T on the controls' inertia schedule (:data:`INERTIA`) with
        its own memory.

        Returns
        -------
        (dz, r·dz, ½ dzᵀ M dz) or None
            With M the shifted matrix; None when no shift up to ``INERTIA.most``
            makes it positive definite (M not finite).
        """
        M = J.T @ kern.S0[n:, n:] @ J + self.penalty_hessian(z)
        r = J.T @ (kern.s0[n:] + kern.time_weight) + gpen
        held = ((z <= self.lo) & (r > 0)) | ((z >= self.hi) & (r < 0))
        dz = np.zeros(self.nz)
        shift = 0.0
        if not held.all():
            fi = np.flatnonzero(~held)
            Mf = M if fi.size == self.nz else M[np.ix_(fi, fi)]
            Mf = np.ascontiguousarray(0.5 * (Mf + Mf.T))
            dzf = np.empty(fi.size)
            shift = shifted_newton_step(Mf, np.ascontiguousarray(r[fi]), self.delta_last,
                                        INERTIA.constants(), dzf)
            if shift < 0.0:
                return None
            if shift > 0.0:
                self.delta_last = shift
            dz[fi] = dzf
        return dz, float(r @ dz), 0.5 * float(dz @ M @ dz + shift * (dz @ dz))


def _narrow(kern, U, lo, hi, failed, delta, model, bisections=3):
    """The least positive definite δ in [failed, delta] to a factor (delta/failed)^(1/8).

    Returns (d1, d2, δ), the model's change terms of δ; the kernels hold its gains.
    """
    last = delta
    for _ in range(bisections):
        mid = math.sqrt(failed * delta)
        ok, d1, d2 = kern.riccati(U, mid, lo, hi)
        last = mid
        if ok:
            delta, model = mid, (d1, d2)
        else:
            failed = mid
    if last != delta:  # the kernels hold the gains of the last δ tried
        kern.riccati(U, delta, lo, hi)
    return model[0], model[1], delta


class StagewiseNewton(Method):
    """Stagewise Newton with feedback rollouts on the layout's decision vector.

    One :meth:`step` is the Riccati recursion at the current trajectory
    (with the inertia correction), the rollouts of its feedback law, and,
    at the step's new trajectory, the stage data of the next recursion,
    which give the loop its gradient there (see the module's docstring).

    Parameters
    ----------
    layout : Layout
        The problem's decision vector (the ``fun`` of
        :func:`mpdopt_cli.optimize.minimize`); its ``p`` is passed to every
        kernel, so a scaled penalty is seen.  The inputs must be the decision
        variables (:func:`applicable`).
    shape : tuple of int
        ``(layout.size,)``.
    box : Box
        The decision vector's bounds.
    options : dict
        Reads ``c1`` (sufficient decrease, a fraction of the predicted one)
        and ``roundoff`` of :data:`mpdopt_cli.optimize.base.OPTIONS`.

    Notes
    -----
    The result's fields beyond the loop's: ``nhev`` (and ``njev``), the
    stagewise Hessians formed; ``nfev``, the layout's evaluation count
    (rollouts and stage data); ``line_search`` "rollout"; ``gains``, the
    feedback gains of the last accepted step's backward pass, per phase
    (N_i, m, n): u = u_plan + K (x - x_plan) at each step (None when the
    start is not finite).
    """

    name = "ddp"
    options = frozenset({"c1", "roundoff"})
    arguments = frozenset()

    @classmethod
    def applicable(cls, layout) -> str | None:
        return applicable(layout)

    @classmethod
    def warm(cls, layout) -> None:
        """Build the layout's kernels (their constructor runs every kernel once) and,
        with optimised durations, compile the durations' shifted Newton step."""
        stagewise_for(layout)
        if len(layout.optimised_phases):
            one = np.ones((1, 1))
            shifted_newton_step(one, np.ones(1), 0.0, INERTIA.constants(), np.empty(1))

    def __init__(self, layout, shape, box: Box, options: dict) -> None:
        from ..backends import Layout

        if not isinstance(layout, Layout):
            raise ValueError("method 'ddp' works on a problem's decision vector: pass its "
                             "Layout as `fun`")
        self.require(layout)
        if tuple(shape) != (layout.size,):
            raise ValueError(f"method 'ddp' takes the layout's decision vector, shape "
                             f"({layout.size},), got {tuple(shape)}")
        self.layout = layout
        self.c1 = float(options["c1"])
        self.roundoff = float(options["roundoff"])
        self.kern = kern = stagewise_for(layout)
        self.K = int(kern.offs[-1])
        m = layout.m
        # the first m entries are step 0's controls: the bounds of every step's
        self.lo, self.hi = box.lb[:m].copy(), box.ub[:m].copy()
        self.dur = _Durations(layout, (box.lb, box.ub))
        self.p = np.ascontiguousarray(layout.p, float)
        self.nodes = _NodeTerms(layout, kern) if layout.node_terms is not None else None
        self.nhev = 0
        #: The gains of the last accepted step's backward pass (None before one).
        self.gains = None
        #: The last shift of the controls' Hessian blocks (0: none yet).
        self.delta_last = 0.0

    def start(self, x):
        layout, kern, dur = self.layout, self.kern, self.dur
        nc, n = layout.n_controls, layout.model.n
        self.U = np.ascontiguousarray(x[:nc].reshape(self.K, layout.m))
        self.z = x[nc:].copy()
        self.T = dur.T(self.z)
        self.X = np.zeros((kern.nodes, n))
        self.U_try, self.X_try = np.empty_like(self.U), np.empty_like(self.X)
        kern.kff[:] = 0.0
        kern.Kfb[:] = 0.0
        U, X, T, p = self.U, self.X, self.T, self.p
        with np.errstate(all="ignore"):
            f = kern.rollout(U.copy(), X, 0.0, T, p, self.lo, self.hi, U, X) + \
                dur.penalty(self.z)[0]
            if self.nodes is not None:
                f += self.nodes.cost(X, U, T, p)
        x = np.concatenate([U.reshape(-1), self.z])
        if not np.isfinite(f):
            return x, f, None
        return x, f, self._gradient()

    def _gradient(self) -> np.ndarray:
        """dJ/dw at the current trajectory; forms its stage data (the next recursion's)."""
        kern, dur, U, X, T, p, z = self.kern, self.dur, self.U, self.X, self.T, self.p, self.z
        n = self.layout.model.n
        # compiled: sets no flags numpy would warn about
        gu = kern.data(U, X, T, p) if self.nodes is None else self.nodes.data(U, X, T, p)
        self.nhev += 1
        self.layout.nfev += 1
        self.gpen = gpen = dur.penalty(z)[1]
        if dur.nz:
            gT = kern.g_aug[:, n:].sum(axis=0) + kern.time_weight
            self.JT = dur.jacobian(z, gT)
            gz = self.JT.T @ gT + gpen
        else:
            self.JT, gz = None, gpen
        return np.concatenate([gu.reshape(-1), gz])

    def step(self, state: State):
        kern, dur, layout, nodes = self.kern, self.dur, self.layout, self.nodes
        U, X, z, T, p, lo, hi = self.U, self.X, self.z, self.T, self.p, self.lo, self.hi
        JT, gpen, n = self.JT, self.gpen, layout.model.n
        f, gnorm, c1 = state.f, state.gnorm, self.c1
        # Inertia correction as Ipopt's (INERTIA): δ = 0 first, then up its
        # schedule (the first bracket [δ/100, δ] narrowed, see _narrow)
        # until every Q_uu is positive definite (the durations' block has
        # its own shift, see _Durations.step).  A rollout that finds no
        # decrease raises δ too (shorter, more gradient-like steps).
        delta = 0.0
        failed = 0.0  # the last δ whose model was not positive definite
        accepted = False
        best = None  # the decrease the least-shifted positive definite model predicts
        while not accepted:
            ok, d1, d2 = kern.riccati(U, delta, lo, hi)
            if not ok:
                failed = delta
            elif self.delta_last == 0.0 and failed > 0.0:
                # a first bracket [δ/100, δ]: narrowed to a factor ~1.8 by
                # bisection in log δ (a few Riccati passes, no rollout)
                d1, d2, delta = _narrow(kern, U, lo, hi, failed, delta, (d1, d2))
                failed = 0.0
            zstep = dur.step(kern, z, JT, gpen, n) if ok and dur.nz else (None, 0.0, 0.0)
            if zstep is None:
                ok = False
            if ok:
                dz, e1, e2 = zstep
                # the model holds up to the projection's first kink along dz
                top = 1.0 if not dur.nz else dur.reach(z, dz)
                if best is None:
                    best = -(d1 + e1 + d2 + e2)
                for alpha in (a * top for a in ALPHAS if top > 0.0):
                    z_new = z if dz is None else np.clip(z + alpha * dz, dur.lo, dur.hi)
                    T_new = T if dz is None else dur.T(z_new)
                    f_new = kern.rollout(U, X, alpha, T_new, p, lo, hi, self.U_try, self.X_try,
                                         T_new - T) + (dur.penalty(z_new)[0]
                                                       if dur.nz else 0.0)
                    if nodes is not None and np.isfinite(f_new):
                        f_new += nodes.cost(self.X_try, self.U_try, T_new, p)
                    layout.nfev += 1
                    predicted = -(alpha * (d1 + e1) + alpha * alpha * (d2 + e2))
                    if np.isfinite(f_new) and f_new < f and f - f_new >= c1 * predicted:
                        accepted = True
                        break
                if accepted:
                    break
                # No step lowers J, and even the Newton model's own minimum
                # (not that of a larger δ, whose prediction shrinks as 1/δ)
                # lies below the round-off of J: nothing left to gain, a success.
                if best <= self.roundoff * max(abs(f), np.finfo(float).tiny):
                    return "roundoff", {}
            delta = INERTIA.after(delta, self.delta_last)
            if delta > INERTIA.most:
                return "line_search", dict(nit=state.nit, gnorm=gnorm,
                                           reason="no decrease along the rollout" if ok else
                                           "no positive definite Newton model")
        if delta > 0.0:
            self.delta_last = delta
        # u = ū + K (x - x̄) about the nominal this pass linearised
        self.gains = kern.gains()
        self.U, self.U_try = self.U_try, U
        self.X, self.X_try = self.X_try, X
        self.z, self.T = z_new, T_new
        f = float(f_new)
        g = self._gradient()
        return Accepted(x=np.concatenate([self.U.reshape(-1), self.z]), f=f, g=g, alpha=alpha)

    def extras(self) -> dict:
        return dict(nfev=self.layout.nfev, njev=self.nhev, nhev=self.nhev,
                    line_search="rollout", gains=self._feedback())

    def _feedback(self):
        """The gains of the last accepted step's backward pass; without one (a
        start that is already a solution) those of a pass at the final point,
        whose stage data are the last formed (δ on the inertia schedule)."""
        if self.gains is not None or not self.nhev:
            return self.gains
        delta = 0.0
        while delta <= INERTIA.most:
            if self.kern.riccati(self.U, delta, self.lo, self.hi)[0]:
                return self.kern.gains()
            delta = INERTIA.after(delta, 0.0)
        return None
