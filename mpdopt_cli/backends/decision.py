"""The decision vector: controls (or rates) of every step, then durations.

w = [U_1.ravel(), ..., U_P.ravel(), z_j for each phase j whose duration is
optimised], U_i of shape (N_i, m) in step order.  :class:`DecisionVector`
packs and unpacks w, gives its initial value and box bounds (control bounds
on the inputs when the inputs are the controls; duration bounds), and takes
a gradient over the backend's inputs (dJ/dU, dJ/dT) to one over w.  Under a
fixed horizon the duration variables z map to durations through a
:class:`~mpdopt_cli.backends.projection.HorizonProjection`.
"""

from __future__ import annotations

import numpy as np

from .projection import HorizonProjection


class DecisionVector:
    """The packing of one problem's decision vector.

    Parameters
    ----------
    model : CompiledModel
    steps : list of int
        Steps N_i of every phase.
    u0 : ndarray, shape (m,)
        The smoothed controls' start value (the last m entries of the start
        state); used with ``node_controls`` only.
    node_controls : bool
        With smoothing, optimise the smoothed controls' node values
        u_1..u_K instead of their rates v (v_k = (u_{k+1} - u_k) / h, an exact
        linear change of variables, since RK4 integrates du/dt = v exactly).
        Box bounds on u are then box bounds on the decision vector and hold
        exactly at every iterate and, u being linear between nodes, at every
        stage too.
    durations : array_like, shape (P,), optional
        Nominal durations (the fixed ones, and the initial guess of the
        optimised ones); default the model's.
    horizon : float, optional
        The fixed horizon the optimised durations share; default the
        model's (None: durations free).
    duration_bounds : list of (float, float), optional
        Bounds of every phase's duration; default the model's.
    """

    def __init__(self, model, steps, u0: np.ndarray, *, node_controls: bool = False,
                 durations=None, horizon: float | None = None, duration_bounds=None) -> None:
        self.model = model
        self.m = model.m
        self.node_controls = node_controls
        self._u0 = u0
        P = len(model.phases)
        #: Steps N_i of every phase.
        self.steps = list(steps)
        #: Where each phase's controls start in w (and its end: P + 1 entries).
        self.offsets = np.concatenate([[0], np.cumsum([N * self.m for N in self.steps])])
        #: Number of control entries of w (they come first).
        self.n_controls = int(self.offsets[-1])
        #: Indices of the phases whose durations are optimised, in phase
        #: order: the duration variables z of w are theirs.
        self.optimised_phases = [i for i, ph in enumerate(model.phases) if ph.optimize_duration]
        #: Length of w.
        self.size = self.n_controls + len(self.optimised_phases)
        #: Nominal duration of every phase, seconds.
        self.durations0 = (np.array([ph.duration for ph in model.phases], float)
                           if durations is None else np.array(durations, float).reshape(-1))
        if self.durations0.shape != (P,) or not (np.isfinite(self.durations0).all()
                                                 and (self.durations0 > 0).all()):
            raise ValueError(f"durations must be {P} finite numbers > 0, got {durations}")
        #: (lower, upper) of every phase's duration (those of optimised phases are used).
        self.duration_bounds = ([ph.duration_bounds for ph in model.phases]
                                if duration_bounds is None else list(duration_bounds))
        #: The horizon the optimised durations share (None: they are free).
        self.horizon: float | None
        #: Their projection onto it (None without a fixed horizon).
        self.projection: HorizonProjection | None = None
        phases = self.optimised_phases
        if not phases:
            self.horizon = None
        elif horizon is not None:
            self.horizon = float(horizon)
        else:
            self.horizon = model.symbolic.horizon
        if self.horizon is not None:
            lo = np.array([self.duration_bounds[i][0] for i in phases], float)
            hi = np.array([self.duration_bounds[i][1] for i in phases], float)
            fixed = sum(self.durations0[i] for i in range(len(self.steps)) if i not in phases)
            self.projection = HorizonProjection(self.horizon, fixed, lo, hi)

    def z(self, w: np.ndarray) -> np.ndarray:
        """The duration variables of w, seconds."""
        return w[self.n_controls:]

    def durations_of(self, z: np.ndarray) -> np.ndarray:
        """All P durations (seconds) for the duration variables z (the optimised
        durations themselves, or projected onto a fixed horizon)."""
        T = self.durations0.astype(np.result_type(z, float))
        if self.optimised_phases:
            T[self.optimised_phases] = z if self.projection is None else self.projection.project(z)[0]
        return T

    def durations(self, w: np.ndarray) -> np.ndarray:
        """All P durations (seconds) at w."""
        return self.durations_of(self.z(w))

    def step_lengths(self, T: np.ndarray) -> np.ndarray:
        """The step h of every step of the horizon, shape (Σ N_i, 1)."""
        return np.concatenate([np.full(N, T[i] / N) for i, N in enumerate(self.steps)])[:, None]

    def split(self, w: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
        """(U_i per phase, durations) from w (the model's inputs: rates with smoothing)."""
        T = self.durations(w)
        if self.node_controls:
            nodes = w[:self.n_controls].reshape(sum(self.steps), self.m)
            prev = np.vstack([self._u0[None].astype(nodes.dtype), nodes[:-1]])
            flat = ((nodes - prev) / self.step_lengths(T)).reshape(-1)
        else:
            flat = w[:self.n_controls]
        U = [flat[self.offsets[i]:self.offsets[i + 1]].reshape(N, self.m)
             for i, N in enumerate(self.steps)]
        return U, T

    def split_flat(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(inputs of all phases as one (K, m) array, durations), for a backend
        that takes them so: no per-phase views to join again."""
        if self.node_controls:
            U, T = self.split(w)
            return np.concatenate(U), T
        return w[:self.n_controls].reshape(sum(self.steps), self.m), self.durations(w)

    def join(self, controls: list[np.ndarray], durations: np.ndarray | None = None) -> np.ndarray:
        """w from U_i per phase and durations (the inverse of :meth:`split`)."""
        T = self.durations0 if durations is None else np.asarray(durations, float)
        flat = np.concatenate([np.asarray(c, float).reshape(len(c), self.m) for c in controls]) \
            if controls else np.zeros((0, self.m))
        if self.node_controls:
            flat = self._u0 + np.cumsum(flat * self.step_lengths(T), axis=0)
        return np.concatenate([flat.reshape(-1), T[self.optimised_phases]])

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
        for k, i in enumerate(self.optimised_phases):
            lo, hi = self.duration_bounds[i]
            lb[self.n_controls + k], ub[self.n_controls + k] = lo, hi
        if np.isinf(lb).all() and np.isinf(ub).all():
            return None
        return lb, ub

    def chain(self, gv: np.ndarray, gT: np.ndarray, w: np.ndarray) -> np.ndarray:
        """∇J over w from dJ/dU (K, m) (all phases' steps) and dJ/dT (P,), owned."""
        if self.node_controls:
            U, T = self.split(w)
            h = self.step_lengths(T)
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
        gz = gT[self.optimised_phases]
        if self.projection is not None:
            # dT/dz = I - 11ᵀ/k on the durations that share the horizon's
            # multiplier, 0 on those held at a bound.
            moving = self.projection.sharing(self.z(w), gz)
            gz = np.where(moving, gz - (gz[moving].mean() if moving.any() else 0.0), 0.0)
        return np.concatenate([gv.reshape(-1), gz])
