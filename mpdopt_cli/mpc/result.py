"""The outcome of a closed loop, shaped like :class:`~mpdopt_cli.result.Result`.

``success``, ``status``, ``message`` as for a solve (status 0 the loop ran to
its end, 1 the plant blew up or a solve failed, 3 interrupted), the per-sample
records of ``closed_loop.csv`` and the numbers of ``summary.json`` (docs/format.md
§8).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..result import PhaseResult


@dataclass
class Trajectory:
    """A trajectory on the plant's step grid: ``t`` (K,), ``x`` (K, n_user), ``u`` (K, m_user).

    ``u[k]`` is the control held from ``t[k]`` on (the last row repeats it).
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray


@dataclass
class MpcResult:
    """Outcome of :func:`mpdopt_cli.mpc.run_mpc`.

    Attributes
    ----------
    t : ndarray, shape (S + 1,)
        Sample times and the end time, seconds.
    phase : list of str
        The plant's phase at each row.
    x, x_measured : ndarray, shape (S + 1, n_user)
        The plant's true state and what the controller measured.
    u : ndarray, shape (S + 1, m_user)
        The first control applied at each sample (the last row repeats it).
    v : ndarray or None
        With smoothing, the first control rate applied at each sample.
    solve_s, iterations, converged : ndarray, shape (S,)
        Per sample: seconds of the solve, its iterations, whether it converged.
    failed : ndarray of bool, shape (S,)
        Samples whose solve failed (the shifted previous plan was applied).
    closed_loop, open_loop, first_plan : Trajectory
        The closed loop, the first plan replayed open loop on the same plant
        and noise, and the first plan as the controller predicted it.
    """

    problem: str
    success: bool
    status: int
    message: str
    mode: str
    sample_time: float
    seed: int
    state_names: list[str]
    control_names: list[str]
    t: np.ndarray
    phase: list[str]
    x: np.ndarray
    x_measured: np.ndarray
    u: np.ndarray
    solve_s: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    failed: np.ndarray
    closed_loop: Trajectory
    open_loop: Trajectory | None
    first_plan: Trajectory | None
    closed_loop_cost: float
    open_loop_cost: float | None
    final_residuals: list[dict[str, Any]]
    v: np.ndarray | None = None
    first_solve_s: float = 0.0
    method: str = ""
    backend: str = ""
    integrator: str = ""
    phases: list[PhaseResult] = field(default_factory=list)
    parameters: dict[str, float] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    wall_time_s: float = 0.0
    source: str | None = None
    problem_spec: Any = None
    report_errors: list[str] = field(default_factory=list)
    runs: list[dict[str, Any]] | None = None
    #: Hard constraints (section 6), None without any: the largest violation of
    #: every state bound and path constraint on the plant's nodes, closed loop
    #: and open-loop replay, and per constraint (name, kind, phase,
    #: max_violation, t_max_violation, open_loop, open_loop_t).
    constraint_violation: float | None = None
    open_loop_constraint_violation: float | None = None
    constraints: list[dict[str, Any]] | None = None
    constraint_state_bounds: dict[str, tuple[float, float]] = field(default_factory=dict)
    constraint_tol: float | None = None
    #: The plant's switches whose time was a decision, seconds (None: the
    #: problem has no such phase end): a guard's crossing or a commanded switch.
    switch_times: list[float] | None = None
    #: Per switch time: "guard" (the plant's crossing) or "switch" (the plan's time).
    switch_kinds: list[str] | None = None
    #: The same switches of the open-loop replay.
    open_loop_switch_times: list[float] | None = None

    @property
    def samples(self) -> int:
        """Samples run (each one solve)."""
        return int(len(self.solve_s))

    @property
    def failures(self) -> int:
        return int(np.count_nonzero(self.failed))

    @property
    def sample_solve_s(self) -> np.ndarray:
        """Solve times of the samples after the first plan (solved before the plant starts)."""
        return np.asarray(self.solve_s[1:], float)

    @property
    def deadline_misses(self) -> int:
        """Samples (after the first plan) whose solve took longer than Ts."""
        return int(np.count_nonzero(self.sample_solve_s > self.sample_time))

    @property
    def fun(self) -> float:
        """The closed loop's J, as ``Result.fun``."""
        return self.closed_loop_cost

    def solve_time_stats(self) -> dict[str, float | None]:
        """``{min, median, p95, max}`` of the per-sample solve times, seconds."""
        s = self.sample_solve_s
        if not s.size:
            return {"min": None, "median": None, "p95": None, "max": None}
        return {"min": float(s.min()), "median": float(np.median(s)),
                "p95": float(np.percentile(s, 95)), "max": float(s.max())}

    def summary(self) -> dict[str, Any]:
        """The content of ``summary.json`` (docs/format.md §8)."""
        return {
            "problem": self.problem,
            "converged": bool(self.success),
            "status": int(self.status),
            "message": self.message,
            "mode": self.mode,
            "sample_time": float(self.sample_time),
            "seed": int(self.seed),
            "samples": self.samples,
            "closed_loop_cost": float(self.closed_loop_cost),
            "open_loop_cost": None if self.open_loop_cost is None else float(self.open_loop_cost),
            "final_residuals": self.final_residuals,
            "constraint_violation": self.constraint_violation,
            "open_loop_constraint_violation": self.open_loop_constraint_violation,
            **({"constraints": self.constraints} if self.constraints is not None else {}),
            **({"constraint_tol": self.constraint_tol}
               if self.constraint_tol is not None else {}),
            **({"switch_times": [float(v) for v in self.switch_times],
                "switch_kinds": list(self.switch_kinds or [])}
               if self.switch_times is not None else {}),
            "solve_time_s": self.solve_time_stats(),
            "first_solve_s": float(self.first_solve_s),
            "deadline_misses": self.deadline_misses,
            "failures": self.failures,
            "iterations": int(np.sum(self.iterations)),
            "wall_time_s": float(self.wall_time_s),
            "timings": {k: float(v) for k, v in self.timings.items()},
            "states": list(self.state_names),
            "controls": list(self.control_names),
            "method": self.method,
            "backend": self.backend,
            "integrator": self.integrator,
            "parameters": dict(self.parameters),
            "source": self.source,
            **({"runs": self.runs} if self.runs is not None else {}),
            **({"report_errors": list(self.report_errors)} if self.report_errors else {}),
        }
