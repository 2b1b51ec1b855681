"""The layout of one problem for the optimisers: decision vector and objective.

:class:`Layout` is what every method works on.  It is the problem's
:class:`~mpdopt_cli.backends.decision.DecisionVector` (controls or rates of
every step, then the optimised durations: packing, initial value, bounds)
with the duration projection of a fixed horizon
(:class:`~mpdopt_cli.backends.projection.HorizonProjection`, or None) and
the :class:`~mpdopt_cli.backends.objective.Objective` that turns a
backend's :class:`~mpdopt_cli.backends.base.Evaluation` into the (J, ∇J) an
optimiser wants.  Each of the three lives in its own module; this one puts
them together and restarts them elsewhere.
"""

from __future__ import annotations

import numpy as np

from .base import Backend, Evaluation
from .decision import DecisionVector
from .objective import Objective
from .projection import HorizonProjection, project_durations

__all__ = ["Layout", "project_durations"]


class Layout(DecisionVector):
    """Decision vector, duration projection and objective of a compiled model.

    Parameters
    ----------
    backend : Backend
        The sweep used to evaluate J and ∇J; its start state and step
        counts are those of the decision vector.
    node_controls : bool
        See :class:`~mpdopt_cli.backends.decision.DecisionVector`.
    durations, horizon, duration_bounds
        See :class:`~mpdopt_cli.backends.decision.DecisionVector`.
    """

    #: μ of the consistency term (see :class:`HorizonProjection`).
    CONSISTENCY = HorizonProjection.CONSISTENCY

    def __init__(self, backend: Backend, *, node_controls: bool = False,
                 durations=None, horizon: float | None = None, duration_bounds=None) -> None:
        model = backend.model
        super().__init__(model, backend.steps, backend.x0[model.n - model.m:],
                         node_controls=node_controls, durations=durations, horizon=horizon,
                         duration_bounds=duration_bounds)
        self.backend = backend
        #: J and its derivatives at a decision vector of this layout.
        self.objective = Objective(backend, self)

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
            and parameter vector ``p`` (penalty scale included) as this one,
            and no node terms (a hook is sized to a grid: set one for the
            new grid).
        """
        backend = self.backend.restarted(x0=x0, t0=t0, steps=steps)
        if horizon is None and durations is not None and self.horizon is not None:
            horizon = float(np.sum(durations))
        new = Layout(backend, node_controls=self.node_controls, durations=durations,
                     horizon=horizon, duration_bounds=duration_bounds)
        new.p = self.p.copy()  # (ddp's kernels follow through ``backend.shared``)
        return new

    # -- the objective's state and methods, as the optimisers call them ------

    @property
    def p(self) -> np.ndarray:
        """The parameter vector every sweep takes (:attr:`Objective.p`)."""
        return self.objective.p

    @p.setter
    def p(self, value: np.ndarray) -> None:
        self.objective.p = value

    @property
    def penalty_scale(self) -> float:
        """Factor on every point-constraint penalty (:attr:`Objective.penalty_scale`)."""
        return self.objective.penalty_scale

    @penalty_scale.setter
    def penalty_scale(self, scale: float) -> None:
        self.objective.penalty_scale = scale

    def set_penalty_scale(self, scale: float) -> None:
        """Scale every point-constraint penalty ½fᵀQf by ``scale`` (1: as written)."""
        self.objective.penalty_scale = scale

    @property
    def nfev(self) -> int:
        """Backend evaluations so far (:attr:`Objective.nfev`; settable, e.g. to 0)."""
        return self.objective.nfev

    @nfev.setter
    def nfev(self, value: int) -> None:
        self.objective.nfev = value

    @property
    def node_terms(self):
        """Extra terms of J at the nodes (:attr:`Objective.node_terms`), or None."""
        return self.objective.node_terms

    @node_terms.setter
    def node_terms(self, hook) -> None:
        self.objective.node_terms = hook

    @property
    def reference(self) -> Backend:
        """A backend that runs in complex arithmetic (:attr:`Objective.reference`)."""
        return self.objective.reference

    def evaluate(self, w: np.ndarray, *, gradient: bool = True) -> Evaluation:
        """The backend's evaluation at w (:meth:`Objective.evaluate`)."""
        return self.objective.evaluate(w, gradient=gradient)

    def gradient_vector(self, ev: Evaluation, w: np.ndarray) -> np.ndarray:
        """∇J over w from an evaluation at w (:meth:`Objective.gradient_vector`)."""
        return self.objective.gradient_vector(ev, w)

    def fun(self, w: np.ndarray) -> tuple[float, np.ndarray]:
        """(J, ∇J) at w (:meth:`Objective.fun`)."""
        return self.objective.fun(w)

    def cost(self, w: np.ndarray) -> float:
        """J at w, forward sweep only (:meth:`Objective.cost`)."""
        return self.objective.cost(w)

    def hessp(self, w: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Hessian of J at w times ``p`` (:meth:`Objective.hessp`)."""
        return self.objective.hessp(w, p)

    # -- the duration projection, as the ddp method calls it -----------------

    def project(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The durations for z under the fixed horizon (:meth:`HorizonProjection.project`)."""
        return self.projection.project(z)

    def sharing(self, z: np.ndarray, gz: np.ndarray) -> np.ndarray:
        """The durations that move with z (:meth:`HorizonProjection.sharing`)."""
        return self.projection.sharing(z, gz)
