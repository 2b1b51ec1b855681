"""The decision vector: controls (or rates) of every step, then durations.

w = [U_1.ravel(), ..., U_P.ravel(), T_j for each phase j whose duration is
optimised], U_i of shape (N_i, m) in step order.  The layout also carries the
box bounds of w (control bounds on the inputs when the inputs are the
controls; duration bounds) and turns a backend's :class:`Evaluation` into the
(J, ∇J) pair an optimiser wants.
"""

from __future__ import annotations

import numpy as np

from ..errors import ProblemError
from .base import Backend, Evaluation


def project_durations(z: np.ndarray, total: float, lo: np.ndarray, hi: np.ndarray):
    """Exact projection onto {Σ T = total, lo <= T <= hi}.

    T = clip(z - τ, lo, hi) with the scalar τ chosen so the sum holds (the
    sum is piecewise linear in τ: found exactly between its breakpoints, then
    τ recomputed in closed form on the free set so the sum is exact and
    complex perturbations of z go through analytically).

    Returns
    -------
    T : ndarray
        The projected durations.
    free : ndarray of bool
        The components not clipped by the projection (where dT/dz = I - 11ᵀ/k).
    """
    if z.size <= _FEW and not np.iscomplexobj(z):
        return _project_few(z, total, lo, hi)
    zr = np.real(z)
    # Σ clip(z - τ, lo, hi) is piecewise linear and non-increasing in τ with
    # breakpoints z - hi and z - lo: evaluate it at all of them, then
    # interpolate exactly inside the bracketing segment.
    knots = np.unique(np.concatenate([zr - hi, zr - lo]))
    sums = np.clip(zr[None, :] - knots[:, None], lo, hi).sum(axis=1)
    j = int(np.searchsorted(-sums, -total, side="left"))  # first knot with sum <= total
    tau = _bracketed_tau(knots, sums, j, total)
    shifted = zr - tau
    T_real = np.clip(shifted, lo, hi)
    # A duration that only touches its bound still moves with z (one-sided
    # derivative): the optimiser's own box decides whether it may leave it.
    slack = 1e-12 * max(1.0, total)  # τ is only good to round-off
    free = (shifted >= lo - slack) & (shifted <= hi + slack)
    T = T_real.astype(np.result_type(z, float))
    if free.any():
        clamped = T_real[~free].sum()
        tau = (z[free].sum() - (total - clamped)) / free.sum()
        T[free] = z[free] - tau
    return T, free


def _bracketed_tau(knots, sums, j: int, total: float) -> float:
    """τ where the piecewise-linear Σ clip(z - τ, lo, hi) meets ``total``.

    ``sums`` are its values at the sorted ``knots`` (arrays or lists), ``j``
    the first knot whose sum is at most ``total``: linear interpolation
    inside the bracketing segment, the end knot outside them.
    """
    if j == 0:
        return knots[0]
    if j >= len(knots):
        return knots[-1]
    s0, s1 = sums[j - 1], sums[j]
    return knots[j - 1] + (knots[j] - knots[j - 1]) * (s0 - total) / (s0 - s1)


#: Up to this many durations the projection runs on Python floats: numpy's
#: per-call overhead on arrays this small cost ~60 µs a projection, which
#: the optimisers ask for several times an iteration.
_FEW = 8


def _project_few(z: np.ndarray, total: float, lo: np.ndarray, hi: np.ndarray):
    """:func:`project_durations` for a few real durations, the same arithmetic
    on Python floats (sums left to right, as numpy's on fewer than 8 terms)."""
    zs, los, his = z.tolist(), lo.tolist(), hi.tolist()
    rows = list(zip(zs, los, his))
    knots = sorted(set([a - b for a, b in zip(zs, his)] + [a - b for a, b in zip(zs, los)]))
    sums = [sum(min(max(a - t, l), h) for a, l, h in rows) for t in knots]
    j = next((i for i, v in enumerate(sums) if v <= total), len(knots))
    tau = _bracketed_tau(knots, sums, j, total)
    slack = 1e-12 * max(1.0, total)
    T, free = [], []
    for a, l, h in rows:
        shifted = a - tau
        T.append(min(max(shifted, l), h))
        free.append(l - slack <= shifted <= h + slack)
    if any(free):
        clamped = sum(t for t, f in zip(T, free) if not f)
        inside = [a for a, f in zip(zs, free) if f]
        tau = (sum(inside) - (total - clamped)) / len(inside)
        T = [a - tau if f else t for a, t, f in zip(zs, T, free)]
    return np.array(T, float), np.array(free, bool)


class Layout:
    """Pack and unpack the decision vector of a compiled model.

    Parameters
    ----------
    backend : Backend
        The sweep used to evaluate J and ∇J.
    node_controls : bool
        With smoothing, optimise the smoothed controls' node values
        u_1..u_K instead of their rates v (v_k = (u_{k+1} - u_k) / h, an exact
        linear change of variables, since RK4 integrates du/dt = v exactly).
        Box bounds on u are then box bounds on the decision vector and hold
        exactly at every iterate and, u being linear between nodes, at every
        stage too.
    """

    def __init__(self, backend: Backend, *, node_controls: bool = False,
                 durations=None, horizon: float | None = None, duration_bounds=None) -> None:
        self.backend = backend
        self.node_controls = node_controls
        model = backend.model
        self.model = model
        self.m = model.m
        P = len(model.phases)
        self.steps = list(getattr(backend, "steps", [ph.steps for ph in model.phases]))
        self.offsets = np.concatenate([[0], np.cumsum([N * self.m for N in self.steps])])
        self.n_controls = int(self.offsets[-1])
        self.free = [i for i, ph in enumerate(model.phases) if ph.optimize_duration]
        self.size = self.n_controls + len(self.free)
        self.durations0 = (np.array([ph.duration for ph in model.phases], float)
                           if durations is None else np.array(durations, float).reshape(-1))
        if self.durations0.shape != (P,) or not (np.isfinite(self.durations0).all()
                                                 and (self.durations0 > 0).all()):
            raise ValueError(f"durations must be {P} finite numbers > 0, got {durations}")
        #: (lower, upper) of every phase's duration (those of optimised phases are used).
        self.duration_bounds = ([ph.duration_bounds for ph in model.phases]
                                if duration_bounds is None else list(duration_bounds))
        self.nfev = 0
        #: Extra terms of J at the nodes (a :data:`~mpdopt_cli.backends.base.NodeHook`),
        #: included by :meth:`fun`, :meth:`cost`, :meth:`evaluate` and :meth:`hessp`.
        self.node_terms = None
        #: Parameter vector passed to every sweep (its last entry scales the
        #: point-constraint penalties: see :meth:`set_penalty_scale`).
        self.p = model.p.copy()
        # With a fixed horizon the optimised durations are the exact projection
        # of their decision variables onto {Σ T = horizon, bounds}.
        if not self.free:
            self.horizon = None
        elif horizon is not None:
            self.horizon = float(horizon)
        else:
            self.horizon = model.symbolic.horizon
        if self.horizon is not None:
            lo = np.array([self.duration_bounds[i][0] for i in self.free], float)
            hi = np.array([self.duration_bounds[i][1] for i in self.free], float)
            fixed = sum(self.durations0[i] for i in range(len(self.steps)) if i not in self.free)
            self._share = (self.horizon - fixed, lo, hi)
            if not lo.sum() <= self.horizon - fixed <= hi.sum():
                raise ProblemError(
                    f"the optimised durations cannot sum to the horizon {self.horizon:g}: "
                    f"their bounds allow {lo.sum():g} to {hi.sum():g} s beside "
                    f"{fixed:g} s of fixed phases", path="horizon")

    def restart(self, x0=None, t0: float = 0.0, steps=None, durations=None, *,
                horizon: float | None = None, duration_bounds=None) -> "Layout":
        """This problem started elsewhere: a new Layout over the same compiled code.

        No code is generated and nothing is compiled: the backend (and the
        ddp method's stagewise kernels, when built) take the start state,
        the start time and the step counts at run time.

        Parameters
        ----------
        x0 : array_like, shape (n,), optional
            Start state of the sweeps (the model's state: with smoothing the
            control states are part of it); default the model's x0.
        t0 : float
            Absolute start time, seconds: every ``t`` in every expression is
            t0 + the time since the start of this horizon.
        steps : list of int, optional
            Steps of every phase (>= 1); default the model's.
        durations : array_like, shape (P,), optional
            Nominal durations (the fixed ones, and the initial guess of the
            optimised ones); default the model's.
        horizon : float, optional
            With optimised durations under a fixed horizon, the horizon of
            the restarted problem; default Σ ``durations`` when they are
            given (the durations are a point of it), else the model's.
        duration_bounds : list of (float, float), optional
            Bounds of every phase's duration; default the model's.

        Returns
        -------
        Layout
            With the new decision-vector size; the same node-control choice
            and parameter vector ``p`` as this one, and no node terms
            (a hook is sized to a grid: set one for the new grid).
        """
        backend = self.backend.restarted(x0=x0, t0=t0, steps=steps)
        if horizon is None and durations is not None and self.horizon is not None:
            horizon = float(np.sum(durations))
        new = Layout(backend, node_controls=self.node_controls, durations=durations,
                     horizon=horizon, duration_bounds=duration_bounds)
        new.p = self.p.copy()  # (ddp's kernels follow through ``backend.shared``)
        return new

    def project(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:func:`project_durations` onto this layout's horizon (read-only arrays).

        The last real answer is kept: an iteration asks for the same z
        several times (durations, the consistency term, the chain rule).
        """
        if np.iscomplexobj(z):
            return project_durations(z, *self._share)
        key = z.tobytes()
        last = getattr(self, "_last_projection", None)
        if last is not None and last[0] == key:
            return last[1]
        T, free = project_durations(z, *self._share)
        T.setflags(write=False)
        free.setflags(write=False)
        self._last_projection = (key, (T, free))
        return T, free

    def durations_of(self, z: np.ndarray) -> np.ndarray:
        """All P durations (seconds) for the duration variables z (the free
        durations themselves, or projected onto a fixed horizon)."""
        T = self.durations0.astype(np.result_type(z, float))
        if self.free:
            T[self.free] = z if self.horizon is None else self.project(z)[0]
        return T

    def _durations(self, w: np.ndarray) -> np.ndarray:
        return self.durations_of(self._z(w))

    def _steps_h(self, T: np.ndarray) -> np.ndarray:
        """The step h of every step of the horizon, shape (Σ N_i, 1)."""
        return np.concatenate([np.full(N, T[i] / N) for i, N in enumerate(self.steps)])[:, None]

    def _u0(self) -> np.ndarray:
        return self.backend.x0[self.model.n - self.m:]

    def set_penalty_scale(self, scale: float) -> None:
        """Scale every point-constraint penalty ½fᵀQf by ``scale`` (1: as written)."""
        self.p = self.p.copy()
        self.p[-1] = float(scale)

    def _z(self, w: np.ndarray) -> np.ndarray:
        """The duration variables of w, seconds."""
        return w[self.n_controls:]

    def split(self, w: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
        """(U_i per phase, durations) from w (the model's inputs: rates with smoothing)."""
        T = self._durations(w)
        if self.node_controls:
            nodes = w[:self.n_controls].reshape(sum(self.steps), self.m)
            prev = np.vstack([self._u0()[None].astype(nodes.dtype), nodes[:-1]])
            flat = ((nodes - prev) / self._steps_h(T)).reshape(-1)
        else:
            flat = w[:self.n_controls]
        U = [flat[self.offsets[i]:self.offsets[i + 1]].reshape(N, self.m)
             for i, N in enumerate(self.steps)]
        return U, T

    def join(self, controls: list[np.ndarray], durations: np.ndarray | None = None) -> np.ndarray:
        """w from U_i per phase and durations (the inverse of :meth:`split`)."""
        T = self.durations0 if durations is None else np.asarray(durations, float)
        flat = np.concatenate([np.asarray(c, float).reshape(len(c), self.m) for c in controls]) \
            if controls else np.zeros((0, self.m))
        if self.node_controls:
            flat = self._u0() + np.cumsum(flat * self._steps_h(T), axis=0)
        return np.concatenate([flat.reshape(-1), T[self.free]])

    def initial(self) -> np.ndarray:
        """The initial guess of section 2: u = 0 (or v = 0), durations as given."""
        return self.join([np.zeros((N, self.m)) for N in self.steps])

    def bounds(self, lower: np.ndarray | None, upper: np.ndarray | None):
        """Box bounds of w, or None when nothing is bounded.

        Parameters
        ----------
        lower, upper : ndarray, shape (m,) or None
            Bounds on the model's inputs (None when the inputs are not
            bounded directly, e.g. with smoothing the bounds are on a state).
        """
        lb = np.full(self.size, -np.inf)
        ub = np.full(self.size, np.inf)
        if lower is not None and self.m:
            lb[:self.n_controls] = np.tile(lower, sum(self.steps))
            ub[:self.n_controls] = np.tile(upper, sum(self.steps))
        for k, i in enumerate(self.free):
            lo, hi = self.duration_bounds[i]
            lb[self.n_controls + k], ub[self.n_controls + k] = lo, hi
        if np.isinf(lb).all() and np.isinf(ub).all():
            return None
        return lb, ub

    def evaluate(self, w: np.ndarray, *, gradient: bool = True) -> Evaluation:
        self.nfev += 1
        U, T = self.split(w)
        if self.node_terms is None:  # (backends that predate node terms keep working)
            return self.backend.evaluate(U, T, self.p, gradient=gradient)
        return self.backend.evaluate(U, T, self.p, gradient=gradient, node_terms=self.node_terms)

    def gradient_vector(self, ev: Evaluation, w: np.ndarray) -> np.ndarray:
        """∇J with respect to w, from the backend's dJ/dU and dJ/dT."""
        gv = np.concatenate([g.reshape(len(g), self.m) for g in ev.grad_u])
        return self._chain(gv, ev.grad_T.copy(), w)

    def _chain(self, gv: np.ndarray, gT: np.ndarray, w: np.ndarray) -> np.ndarray:
        """∇J over w from dJ/dU (K, m) (all phases' steps) and dJ/dT (P,), owned."""
        if self.node_controls:
            U, T = self.split(w)
            h = self._steps_h(T)
            # v_k = (u_{k+1} - u_k)/h_k: ∂J/∂u_j = g_{j-1}/h_{j-1} - g_j/h_j (j = k+1).
            a = gv / h
            gnode = a - np.vstack([a[1:], np.zeros((1, self.m))])
            # v_k = N_i Δu_k / T_i also moves with T_i: ∂v/∂T_i = -v / T_i.
            V = np.concatenate([u.reshape(len(u), self.m) for u in U])
            start = 0
            for i, N in enumerate(self.steps):
                gT[i] -= np.sum(gv[start:start + N] * V[start:start + N]) / T[i]
                start += N
            gv = gnode
        gz = gT[self.free]
        if self.horizon is not None:
            # dT/dz = I - 11ᵀ/k on the durations that share the horizon's
            # multiplier, 0 on those held at a bound.
            free = self.sharing(self._z(w), gz)
            gz = np.where(free, gz - (gz[free].mean() if free.any() else 0.0), 0.0)
        return np.concatenate([gv.reshape(-1), gz])

    def sharing(self, z: np.ndarray, gz: np.ndarray) -> np.ndarray:
        """The durations that move with z under the horizon, given dJ/dT.

        Where a duration only touches its bound, P(z) has a one-sided
        derivative: it moves with z as long as the shift of the others does
        not push it out.  Which side descent sees depends on the gradient: a
        duration stays on its bound when its reduced gradient gz_i - λ
        points out of the box, λ the horizon's multiplier, and then λ is the
        mean over the others only.  (The mean over all durations makes the
        projected gradient point where the projection cancels it, and a
        line search fails at a minimum.)  The free set is that of the
        steepest descent direction on the tangent cone, d = Π(-gz) over
        {Σ d = 0, d_i >= 0 on a lower bound, d_i <= 0 on an upper one}: d
        is clip(λ - gz, l, u) with λ making the sum 0, the projection of
        :func:`project_durations` with a zero total.

        Parameters
        ----------
        z : ndarray, shape (nz,)
            Duration variables.
        gz : ndarray, shape (nz,)
            dJ/dT of the optimised durations.

        Returns
        -------
        ndarray of bool, shape (nz,)
            Where dT/dz = I - 11ᵀ/k (k their number); 0 elsewhere.
        """
        T, free = self.project(z)
        total, lo, hi = self._share
        slack = 1e-12 * max(1.0, total)
        at_lo = free & (T <= lo + slack)
        at_hi = free & (T >= hi - slack)
        if not (at_lo.any() or at_hi.any()):
            return free
        gr = np.real(np.asarray(gz))  # a complex step keeps the real point's set
        if not np.isfinite(gr).all():
            return free
        # Finite stand-ins for the unbounded sides: |d_i| <= 2 max|gz| at the root.
        big = 4.0 * float(np.max(np.abs(gr[free]))) + 1.0
        lower = np.where(at_lo, 0.0, -big)[free]
        upper = np.where(at_hi, 0.0, big)[free]
        _, inside = project_durations(-gr[free], 0.0, lower, upper)
        held = np.zeros_like(free)
        d_free = np.flatnonzero(free)
        # a component clipped to its cone bound 0 is held; one at ±big cannot be
        held[d_free] = ~inside & (at_lo | at_hi)[free]
        return free & ~held

    def _flat(self, w: np.ndarray):
        """(inputs of all phases as one (K, m) array, durations), for a compiled
        backend that takes them so: no per-phase views to join again."""
        if self.node_controls:
            U, T = self.split(w)
            return np.concatenate(U), T
        return w[:self.n_controls].reshape(sum(self.steps), self.m), self._durations(w)

    def fun(self, w: np.ndarray) -> tuple[float, np.ndarray]:
        """(J, ∇J) at w: what the optimisers call."""
        lean = getattr(self.backend, "cost_and_gradient", None)
        if lean is not None and np.isrealobj(w) and self.node_terms is None:
            # J and its gradient only: no states, residuals or per-phase copies
            self.nfev += 1
            U, T = self._flat(w)
            # dJ/dT only where w holds durations or node values (see _chain)
            cost, gv, gT = lean(U, T, self.p,
                                durations_gradient=bool(self.free) or self.node_controls)
            if gv is None:
                return np.inf, np.zeros_like(w)
            g = self._chain(gv, gT, w)
        else:
            ev = self.evaluate(w, gradient=True)
            if not np.isfinite(ev.cost):
                return np.inf, np.zeros_like(w)
            cost, g = ev.cost, self.gradient_vector(ev, w)
        if self.horizon is None:
            return float(cost), g
        pen, gpen = self._consistency(w)
        return float(cost) + pen, g + gpen

    def _consistency(self, w: np.ndarray) -> tuple[float, np.ndarray]:
        """½ μ |z - P(z)|² on the duration variables under a fixed horizon.

        J(P(z)) is flat in z wherever the projection clamps all durations but
        one; this term, zero on the feasible set (so the optimum is that of
        J), pulls z back onto it so the iteration cannot stall there.
        """
        g = np.zeros(w.shape, np.result_type(w, float))
        if self.horizon is None:
            return 0.0, g
        z = self._z(w)
        T, free = self.project(z)
        d = z - T
        # d(z - P(z))/dz = I - J_P, with J_P = I - 11ᵀ/k on the free set, 0 off it.
        g[self.n_controls:] = self.CONSISTENCY * self._off_manifold(d, free)
        return 0.5 * self.CONSISTENCY * float(np.real(d @ d)), g

    @staticmethod
    def _off_manifold(d: np.ndarray, free: np.ndarray) -> np.ndarray:
        """(I - J_P)ᵀ d: the mean over the free durations, d itself on the clamped."""
        out = d.copy()
        if free.any():
            out[free] = d[free].mean()
        return out

    #: μ of the consistency term, per second² of duration mismatch.
    CONSISTENCY = 1.0

    def hessp(self, w: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Hessian of J times ``p``: the complex step of the adjoint gradient.

        ∇J(w + iεp) = ∇J(w) + iε H p + O(ε²): the imaginary part of one
        complex forward + adjoint sweep of the reference backend is H p
        without subtraction error, i.e. a forward-over-reverse second-order
        adjoint carried in complex arithmetic (exact to round-off for
        ε = 1e-30).
        """
        eps = 1e-30
        scale = float(np.max(np.abs(p))) or 1.0
        wc = w + 1j * (eps / scale) * p
        U, T = self.split(wc)
        ev = self.reference.evaluate(U, T, self.p, gradient=True, node_terms=self.node_terms)
        Hp = np.imag(self.gradient_vector(ev, wc)) * (scale / eps)
        if self.horizon is not None:  # the consistency term's (Gauss-Newton) Hessian
            _, free = self.project(self._z(w))
            q = self._off_manifold(p[self.n_controls:], free)
            Hp[self.n_controls:] += self.CONSISTENCY * self._off_manifold(q, free)
        return Hp

    @property
    def reference(self) -> Backend:
        """A backend that runs in complex arithmetic: this one, or the numpy reference."""
        if getattr(self, "_reference", None) is None:
            from .numpy_backend import NumpyBackend
            b = self.backend
            self._reference = (b if getattr(b, "complex_ok", False) or isinstance(b, NumpyBackend)
                               else NumpyBackend(self.model).restarted(b.x0, b.t0, b.steps))
        return self._reference

    def cost(self, w: np.ndarray) -> float:
        """J at w, forward sweep only (what :meth:`fun` returns, without ∇J)."""
        self.nfev += 1
        if self.node_terms is not None:
            U, T = self.split(w)
            J = self.backend.cost(U, T, self.p, node_terms=self.node_terms)
        else:
            flat = getattr(self.backend, "cost_and_gradient", None) is not None
            U, T = self._flat(w) if flat else self.split(w)
            J = self.backend.cost(U, T, self.p)
        if not np.isfinite(J):
            return np.inf
        return J if self.horizon is None else J + self._consistency(w)[0]
