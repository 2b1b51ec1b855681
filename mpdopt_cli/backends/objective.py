"""The objective over the decision vector: J, ∇J, J alone and H·p.

:class:`Objective` evaluates a backend at a decision vector
(:class:`~mpdopt_cli.backends.decision.DecisionVector`), with the node terms
of the hard constraints when set, and adds the duration projection's
consistency term under a fixed horizon.  The kernels read the penalty scale
of the point constraints as the last entry of their parameter vector; here
it is a named value (:attr:`Objective.penalty_scale`) beside the model's
parameter values (:attr:`Objective.parameters`), and the vector the kernels
take (:attr:`Objective.p`) is made from the two.
"""

from __future__ import annotations

import numpy as np

from .base import Backend, Evaluation
from .decision import DecisionVector


class Objective:
    """J(w) of one decision vector on one backend.

    Parameters
    ----------
    backend : Backend
        The sweep used to evaluate J and ∇J.
    vector : DecisionVector
        How w maps to the backend's inputs.
    """

    def __init__(self, backend: Backend, vector: DecisionVector) -> None:
        self.backend = backend
        self.vector = vector
        #: Backend evaluations asked for (J, ∇J or both count one each).
        self.nfev = 0
        #: Extra terms of J at the nodes (a :data:`~mpdopt_cli.backends.base.NodeHook`),
        #: included by :meth:`fun`, :meth:`cost`, :meth:`evaluate` and :meth:`hessp`.
        self.node_terms = None
        self._reference: Backend | None = None
        self.p = backend.model.p.copy()

    @property
    def parameters(self) -> np.ndarray:
        """The model's parameter values (without the penalty scale), read-only."""
        return self._p[:-1].copy()

    @property
    def penalty_scale(self) -> float:
        """Factor on every point-constraint penalty ½fᵀQf (1: the problem as written)."""
        return float(self._p[-1])

    @penalty_scale.setter
    def penalty_scale(self, scale: float) -> None:
        # a new vector: one taken before (the problem as written) keeps its scale
        self._p = np.append(self._p[:-1], float(scale))

    @property
    def p(self) -> np.ndarray:
        """The parameter vector every sweep takes: :attr:`parameters`, then
        :attr:`penalty_scale` (the kernels' layout)."""
        return self._p

    @p.setter
    def p(self, value: np.ndarray) -> None:
        value = np.asarray(value)
        if value.shape != self.backend.model.p.shape:
            raise ValueError(f"p must have the model's {self.backend.model.p.size} entries "
                             f"(its parameters, then the penalty scale), got shape {value.shape}")
        self._p = value

    def evaluate(self, w: np.ndarray, *, gradient: bool = True) -> Evaluation:
        """The backend's :class:`Evaluation` at w (with the node terms when set)."""
        self.nfev += 1
        U, T = self.vector.split(w)
        return self.backend.evaluate(U, T, self.p, gradient=gradient, node_terms=self.node_terms)

    def gradient_vector(self, ev: Evaluation, w: np.ndarray) -> np.ndarray:
        """∇J with respect to w, from the backend's dJ/dU and dJ/dT."""
        gv = np.concatenate([g.reshape(len(g), self.vector.m) for g in ev.grad_u])
        return self.vector.chain(gv, ev.grad_T.copy(), w)

    def fun(self, w: np.ndarray) -> tuple[float, np.ndarray]:
        """(J, ∇J) at w: what the optimisers call."""
        vector = self.vector
        cost_and_gradient = self.backend.cost_and_gradient
        if cost_and_gradient is not None and np.isrealobj(w) and self.node_terms is None:
            # J and its gradient only: no states, residuals or per-phase copies
            self.nfev += 1
            U, T = vector.split_flat(w)
            # dJ/dT only where w holds durations or node values (see DecisionVector.chain)
            cost, gv, gT = cost_and_gradient(
                U, T, self.p,
                durations_gradient=bool(vector.optimised_phases) or vector.node_controls)
            if gv is None:
                return np.inf, np.zeros_like(w)
            g = vector.chain(gv, gT, w)
        else:
            ev = self.evaluate(w, gradient=True)
            if not np.isfinite(ev.cost):
                return np.inf, np.zeros_like(w)
            cost, g = ev.cost, self.gradient_vector(ev, w)
        if vector.projection is None:
            return float(cost), g
        pen, gpen = self.consistency(w)
        return float(cost) + pen, g + gpen

    def consistency(self, w: np.ndarray) -> tuple[float, np.ndarray]:
        """The projection's consistency term at w and its gradient over w (zero
        without a fixed horizon): see
        :meth:`~mpdopt_cli.backends.projection.HorizonProjection.consistency`."""
        g = np.zeros(w.shape, np.result_type(w, float))
        projection = self.vector.projection
        if projection is None:
            return 0.0, g
        value, g[self.vector.n_controls:] = projection.consistency(self.vector.z(w))
        return value, g

    def cost(self, w: np.ndarray) -> float:
        """J at w, forward sweep only (what :meth:`fun` returns, without ∇J)."""
        self.nfev += 1
        vector = self.vector
        if self.node_terms is not None:
            U, T = vector.split(w)
            J = self.backend.cost(U, T, self.p, node_terms=self.node_terms)
        else:
            # a backend with the fast path takes all phases' inputs as one array
            flat = self.backend.cost_and_gradient is not None
            U, T = vector.split_flat(w) if flat else vector.split(w)
            J = self.backend.cost(U, T, self.p)
        if not np.isfinite(J):
            return np.inf
        return J if vector.projection is None else J + self.consistency(w)[0]

    def hessp(self, w: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Hessian of J times ``p``: the complex step of the adjoint gradient.

        ∇J(w + iεp) = ∇J(w) + iε H p + O(ε²): the imaginary part of one
        complex forward + adjoint sweep of the reference backend is H p
        without subtraction error, i.e. a forward-over-reverse second-order
        adjoint carried in complex arithmetic (exact to round-off for
        ε = 1e-30).
        """
        vector = self.vector
        eps = 1e-30
        scale = float(np.max(np.abs(p))) or 1.0
        wc = w + 1j * (eps / scale) * p
        U, T = vector.split(wc)
        ev = self.reference.evaluate(U, T, self.p, gradient=True, node_terms=self.node_terms)
        Hp = np.imag(self.gradient_vector(ev, wc)) * (scale / eps)
        if vector.projection is not None:  # the consistency term's (Gauss-Newton) Hessian
            nc = vector.n_controls
            Hp[nc:] += vector.projection.consistency_hessp(vector.z(w), p[nc:])
        return Hp

    @property
    def reference(self) -> Backend:
        """A backend that runs in complex arithmetic: this one, or the numpy reference."""
        if self._reference is None:
            b = self.backend
            if b.complex_ok:
                self._reference = b
            else:
                from .numpy_backend import NumpyBackend
                self._reference = NumpyBackend(b.model).restarted(b.x0, b.t0, b.steps)
        return self._reference
