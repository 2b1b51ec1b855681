"""The result of a solve, shaped like scipy's ``OptimizeResult``.

A :class:`Result` carries everything the reporters need: the optimiser's
outcome (``success``, ``message``, ``nit``, ``cost_history``) and the optimal
trajectory on the node grid of docs/format.md §3 (one row per node of
every phase, so a switch time appears twice).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class PhaseResult:
    """One phase of the solved horizon.

    Attributes
    ----------
    name : str
        The phase's name.
    t_start, t_end : float
        Start and end time since the start of the horizon, seconds.
    steps : int
        RK4 steps in the phase.
    running_cost : float
        The running cost accumulated over the phase (its share of q).
    point_cost : float
        Φ_i: the point constraint penalty plus the terminal term.
    residual : float or None
        |f_i| (Euclidean norm) of the point constraint at the phase's end, or
        None when the phase has no point constraint.
    """

    name: str
    t_start: float
    t_end: float
    steps: int
    running_cost: float = 0.0
    point_cost: float = 0.0
    residual: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "t_start": self.t_start, "t_end": self.t_end,
                "steps": self.steps, "running_cost": self.running_cost,
                "point_cost": self.point_cost, "residual": self.residual}


@dataclass
class Result:
    """Outcome of :func:`mpdopt_cli.solve`.

    Attributes
    ----------
    problem : str
        The problem's name.
    success : bool
        True when a stopping test (``tol`` or ``gtol``) was met.
    status : Status
        :class:`~mpdopt_cli.status.Status` (an ``IntEnum``):
        0 converged, 1 iteration limit, 2 solver failure, 3 stopped from
        outside (a callback or an interrupt).
    message : str
        Why it stopped, with the fix where there is one (for people; code
        reads ``status`` and ``cause``).
    cause : str or None
        Why it stopped, for code: the method's key of
        :data:`~mpdopt_cli.status.OUTCOMES` (``"gtol_scaled"``,
        ``"max_iter"``, ``"interrupted"``, ...), ``"trajectory_not_finite"``
        where the final or initial trajectory is not finite, or
        ``"constraints_<why>"`` where the hard-constraint loop decided
        (``iterations``, ``stalled``, ``capped``, ``inner``, ``outer``);
        None for a result read back from a folder.
    nit, nfev : int
        Iterations and cost evaluations.
    cost : float
        Final J.
    cost_history : list of float
        J at every iteration, starting with the initial guess.
    gradient_norm : float
        Infinity norm of the (projected) gradient at the final iterate.
    t : ndarray, shape (K,)
        Node times, seconds; K = Σ_i (steps_i + 1).
    phase_index : ndarray of int, shape (K,)
        Index of the phase each node belongs to.
    x : ndarray, shape (K, n)
        The user's states at the nodes.
    u : ndarray, shape (K, m)
        Controls on each row, as docs/format.md §3 lays them out.
    v : ndarray, shape (K, m) or None
        Control rates with smoothing on, else None.
    w : ndarray
        The optimiser's decision vector (controls or rates, then durations).
    report_errors : list of str
        Figures that could not be drawn when the results folder was written
        (the data files are written regardless).
    """

    problem: str
    success: bool
    status: int
    message: str
    nit: int
    nfev: int
    cost: float
    cost_history: list[float]
    gradient_norm: float
    state_names: list[str]
    control_names: list[str]
    phases: list[PhaseResult]
    t: np.ndarray
    phase_index: np.ndarray
    x: np.ndarray
    u: np.ndarray
    v: np.ndarray | None = None
    w: np.ndarray | None = None
    smoothing: bool = False
    wall_time_s: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)
    method: str = ""
    line_search: str = ""
    backend: str = ""
    parameters: dict[str, float] = field(default_factory=dict)
    durations: list[float] = field(default_factory=list)
    active_bound_fraction: dict[str, float] = field(default_factory=dict)
    projected_gradient_norm: float | None = None
    failure: dict[str, Any] | None = None
    source: str | None = None
    problem_spec: Any = None
    report_errors: list[str] = field(default_factory=list)
    #: Why it stopped, for code (see the class docstring).
    cause: str | None = None
    #: Feedback gains of the ddp method, per phase (N_i, m, n): between two
    #: plans u = u_plan + K (x - x_plan) at each step; None for other methods.
    gains: list[np.ndarray] | None = None
    #: Largest violation of a hard constraint (None: the problem has none).
    constraint_violation: float | None = None
    #: One dict per hard constraint (see :func:`mpdopt_cli.constraints.report`):
    #: name, kind, phase, max_violation, t_max_violation, active_nodes,
    #: multiplier_max, and t, g, lower, upper, multiplier (per node, in J per
    #: unit of g: the sensitivity of J to the bound), state; None without any.
    constraints: list[dict[str, Any]] | None = None
    #: State name -> (lower, upper) of ``[state_bounds]``.
    constraint_state_bounds: dict[str, tuple[float, float]] = field(default_factory=dict)
    #: Whether a constraint's penalty reached its cap.
    penalty_capped: bool = False
    #: Augmented-Lagrangian outer iterations.
    outer_iterations: int = 0
    #: Multipliers, penalties and scales of the final iterate (a warm start
    #: ``solve(init=result)`` goes on from them when the constraints are the same).
    constraint_state: Any = None
    #: Where the default replaced an initial guess whose rollout is not
    #: finite (:func:`mpdopt_cli.start.finite_start`): ``rule`` ("shortened"
    #: or "prefix"), ``note`` (what was done) and ``nit`` (iterations the
    #: rule's own solves took); None when the solve began at the guess.
    start: dict[str, Any] | None = None

    @property
    def fun(self) -> float:
        """Alias of :attr:`cost`, as in scipy."""
        return self.cost

    @property
    def converged(self) -> bool:
        return self.success

    @property
    def cost_terms(self) -> dict[str, list[float]]:
        return {"running": [p.running_cost for p in self.phases],
                "point": [p.point_cost for p in self.phases]}

    def summary(self) -> dict[str, Any]:
        """The content of ``summary.json`` (docs/format.md §3)."""
        return {
            "problem": self.problem,
            "cost": float(self.cost),
            "iterations": int(self.nit),
            "converged": bool(self.success),
            "status": int(self.status),
            "message": self.message,
            "cost_history": [float(c) for c in self.cost_history],
            "gradient_norm": float(self.gradient_norm),
            "projected_gradient_norm": (None if self.projected_gradient_norm is None
                                        else float(self.projected_gradient_norm)),
            "wall_time_s": float(self.wall_time_s),
            "timings": {k: float(v) for k, v in self.timings.items()},
            "phases": [p.to_dict() for p in self.phases],
            "cost_terms": self.cost_terms,
            "states": list(self.state_names),
            "controls": list(self.control_names),
            "smoothing": bool(self.smoothing),
            "method": self.method,
            "line_search": self.line_search,
            "backend": self.backend,
            "function_evaluations": int(self.nfev),
            "durations": [float(d) for d in self.durations],
            "active_bound_fraction": dict(self.active_bound_fraction),
            "parameters": dict(self.parameters),
            "failure": self.failure,
            "source": self.source,
            **({"report_errors": list(self.report_errors)} if self.report_errors else {}),
            **({"start": dict(self.start)} if self.start is not None else {}),
        }
