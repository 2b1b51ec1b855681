"""The closed loop: measure, plan, apply for Ts, again; then the open-loop replay.

At each sample time t_s = s Ts the controller measures the plant's state
(plus measurement noise), solves from it and applies the plan's controls,
each held on its step, until t_s + Ts; then the process noise of the sample
is added to the plant's state.  All noise is drawn up front from one seeded
``numpy.random.Generator`` (process noise first, then one measurement per
step node), so the same seed gives the same loop bit for bit and the
open-loop replay of the first plan meets exactly the same noise.

The first plan, at t = 0, is solved as ``mpdopt solve`` would ([solver]
max_iter, penalty continuation), before the plant starts: its time is
``first_solve_s``, not one of the samples' solve times, and it is the plan
the open-loop replay applies.  The samples after it are warm-started and
limited to ``[mpc] max_iter`` iterations.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Callable

import numpy as np

from .. import api
from ..spec import Problem, load_problem
from ..spec.mpc import check_mpc
from .controller import Controller, PlanFailed, failed as solve_failed
from .plant import Plant, PlantBlowup
from .result import MpcResult, Trajectory

#: ``progress(done, total, t, solve_s, iterations, converged)`` after every sample.
SampleCallback = Callable[[int, int, float, float, int, bool], None]


def schedule(problem) -> list[tuple[int, int, int, float]]:
    """Per sample: (phase, step of the phase at the sample, steps in the sample, h).

    In receding mode every sample is in the first phase's grid (the plan's
    first Ts always lies there).
    """
    mpc = problem.mpc
    Ts = mpc.sample_time
    durations = [ph.duration for ph in problem.phases]
    duration = math.fsum(durations) if mpc.duration is None else mpc.duration
    S = int(round(duration / Ts))
    starts = np.concatenate([[0.0], np.cumsum(durations)])
    out = []
    for s in range(S):
        t = s * Ts
        j = 0
        if mpc.mode == "shrinking":
            j = int(np.searchsorted(starts, t + 1e-9 * Ts, side="right") - 1)
            j = min(j, len(durations) - 1)
        h = durations[j] / problem.phases[j].steps
        k = int(round((t - starts[j]) / h)) if mpc.mode == "shrinking" else 0
        out.append((j, k, int(round(Ts / h)), h))
    return out


class _Sim:
    """The plant's state along one run, with its cost and the fine trajectory."""

    def __init__(self, plant: Plant, smoothing: bool) -> None:
        self.plant = plant
        self.smoothing = smoothing
        self.x = plant.x0.copy()
        self.q = 0.0
        self.point = 0.0
        self.residuals: dict[int, float] = {}
        self.t = [0.0]
        self.xs = [self.x.copy()]
        self.us: list[np.ndarray] = []
        self.phases: list[int] = []  # the phase of every step
        self.last_u = None
        #: (row of x+ in xs, x-) at each switch whose reset moved the state
        self.jumps: list[tuple[int, np.ndarray]] = []

    def step(self, u: np.ndarray, t: float, h: float, phase: int) -> None:
        self.x, dq = self.plant.advance(self.x, u, t, h, phase)
        self.q += dq
        self.last_u = u
        self.us.append(np.array(u, float))
        self.phases.append(phase)
        self.t.append(t + h)
        self.xs.append(self.x.copy())

    def step_guarded(self, u: np.ndarray, t: float, h: float, phase: int) -> float | None:
        """As :meth:`step`, stopping at the phase's guard crossing (its time, or None)."""
        self.x, dq, hit = self.plant.advance_guarded(self.x, u, t, h, phase)
        self.q += dq
        self.last_u = u
        self.us.append(np.array(u, float))
        self.phases.append(phase)
        self.t.append(t + h if hit is None else hit)
        self.xs.append(self.x.copy())
        return hit

    def jump(self, x_plus: np.ndarray) -> None:
        """The next phase starts at ``x_plus`` (its reset of the current state), here.

        The steps keep one row per node (x+, where the next phase's steps
        start); :meth:`trajectory` also shows x- there, as ``trajectory.csv``
        shows a switch in two rows.
        """
        x_plus = np.asarray(x_plus, float)
        if not np.array_equal(x_plus, self.x):
            self.jumps.append((len(self.xs) - 1, self.x.copy()))
        self.x = x_plus.copy()
        self.xs[-1] = self.x.copy()

    def disturb(self, w: np.ndarray) -> None:
        self.x[:len(w)] += w
        self.xs[-1] = self.x.copy()

    def end_phase(self, t: float, phase: int) -> None:
        Phi, res = self.plant.point(self.x, self.last_u, t, phase)
        self.point += Phi
        if len(res):
            self.residuals[phase] = float(np.linalg.norm(res))

    def cost(self) -> float:
        return self.q + self.point + self.plant.time_weight * self.t[-1]

    def trajectory(self) -> Trajectory:
        X, T = np.array(self.xs), np.array(self.t)
        n = self.plant.n_user
        U = None if self.smoothing else (
            np.array(self.us + self.us[-1:]) if self.us else np.zeros((len(X), 0)))
        for row, x_minus in reversed(self.jumps):  # x- before x+, at the same time
            X = np.insert(X, row, x_minus, axis=0)
            T = np.insert(T, row, T[row])
            if U is not None:  # the control held up to the switch
                U = np.insert(U, row, U[max(row - 1, 0)], axis=0)
        if self.smoothing:
            U = X[:, n:]
        return Trajectory(t=T, x=X[:, :n], u=U)


def run_mpc(problem: Problem | str | Path, *, prep=None, backend: str | None = None,
            seed: int | None = None, max_iter: int | None = None,
            progress: SampleCallback | None = None, replay: bool = True,
            timings: dict[str, float] | None = None) -> MpcResult:
    """Run the problem's ``[mpc]`` loop against its simulated plant.

    Parameters
    ----------
    problem : Problem or path
        A problem with an ``[mpc]`` table.
    prep : Prepared, optional
        The compiled problem (compiled here when not given).
    backend : str, optional
        Overrides ``solver.backend`` when compiling here.
    seed : int, optional
        Overrides ``[mpc.plant] seed``.
    max_iter : int, optional
        Overrides ``[mpc] max_iter`` (iterations per sample).
    progress : callable, optional
        :data:`SampleCallback`, called after every sample.
    replay : bool
        Also replay the first plan open loop (``open_loop_cost``).
    timings : dict, optional
        Timings already spent (``load_s``).

    Returns
    -------
    MpcResult
        Status 0 when the loop ran to its end, 1 when the plant blew up or a
        solve failed, 3 when interrupted (the samples run so far).

    Raises
    ------
    ProblemError
        No or a bad ``[mpc]`` table.
    SolverError
        The first plan could not be computed.
    """
    started = time.perf_counter()
    if not isinstance(problem, Problem):
        problem = load_problem(problem)
    mpc = check_mpc(problem)
    if prep is None:
        prep = api.prepare(problem, backend=backend, repeated=True)  # compiled kernels
    from .switched import has_decided_end, run_switched
    if has_decided_end(problem):  # a guard's crossing or a commanded switch ends a phase
        return run_switched(problem, prep, seed=seed, max_iter=max_iter, progress=progress,
                            replay=replay, timings=timings, started=started)
    seed = mpc.plant.seed if seed is None else int(seed)
    plan_grid = schedule(problem)
    plant = Plant(prep, problem)
    controller = Controller(prep, problem, [j for j, *_ in plan_grid], max_iter=max_iter)
    sym = prep.compiled.symbolic
    nu, names = plant.n_user, list(problem.phase_names)
    Ts, S = mpc.sample_time, len(plan_grid)
    total_steps = sum(n for _, _, n, _ in plan_grid)
    sigma_p = np.array([mpc.plant.process_noise.get(s, 0.0) for s in sym.state_names])
    sigma_m = np.array([mpc.plant.measurement_noise.get(s, 0.0) for s in sym.state_names])
    rng = np.random.default_rng(seed)
    process = rng.standard_normal((S, nu)) * (sigma_p * math.sqrt(Ts))
    measure = rng.standard_normal((total_steps + 1, nu)) * sigma_m
    starts = np.concatenate([[0.0], np.cumsum([ph.duration for ph in problem.phases])])
    lower, upper = sym.control_lower, sym.control_upper
    bounded = not sym.smoothing and (np.isfinite(lower).any() or np.isfinite(upper).any())

    def ends_phase(s: int, j: int) -> bool:
        if mpc.mode == "receding":
            return s == S - 1
        return abs((s + 1) * Ts - starts[j + 1]) <= 1e-9 * max(1.0, starts[j + 1])

    sim = _Sim(plant, sym.smoothing)
    rows_t, rows_phase, rows_x, rows_y, rows_u, rows_v = [], [], [], [], [], []
    solve_s, iters, conv, failed = [], [], [], []
    plan = first = None
    first_solve_s, prev_n, g = 0.0, 0, 0
    status, message = 0, f"the loop ran to its end ({S} samples)"
    try:
        for s, (j, k, n_s, h) in enumerate(plan_grid):
            t_s = s * Ts
            pj = 0 if mpc.mode == "receding" else j
            y = sim.x.copy()
            y[:nu] += measure[g]
            warm = plan.shifted(prev_n) if plan is not None else None
            # a suffix the file's x0 could not start is built now, outside the solve's time
            controller.prep_for(pj, [y, None if warm is None else warm.X[0]])
            tic = time.perf_counter()
            new, res = controller.solve(y, t_s, j, k, warm,
                                        max_iter=problem.solver.max_iter if s == 0 else None)
            dt = time.perf_counter() - tic
            if new is None:
                if warm is None:
                    raise PlanFailed(f"the first plan failed: {res.message}")
                new = warm
            plan = new
            if first is None:
                first, first_solve_s = plan, dt
            rows_t.append(t_s)
            rows_phase.append(names[pj])
            rows_x.append(sim.x[:nu].copy())
            rows_y.append(y[:nu].copy())
            u_state = sim.x[nu:].copy()  # with smoothing the controls are states
            solve_s.append(dt)
            iters.append(int(res.nit))
            conv.append(bool(res.success))
            failed.append(solve_failed(res))
            for i in range(n_s):
                u = plan.U[i]
                if controller.feedback and plan.gains is not None:
                    yi = y if i == 0 else _measured(sim.x, measure[g + i], nu)
                    u = u + plan.gains[i] @ (yi - plan.X[i])
                    if bounded:
                        u = np.clip(u, lower, upper)
                if i == 0:  # recorded before the plant moves (which may blow up)
                    rows_u.append(u_state if sym.smoothing else u)
                    rows_v.append(u)
                sim.step(u, t_s + i * h, h, pj)
            g += n_s
            sim.disturb(process[s])
            if ends_phase(s, pj):
                sim.end_phase((s + 1) * Ts, pj)
            prev_n = n_s
            if progress is not None:
                progress(s + 1, S, t_s, dt, int(res.nit), bool(res.success))
    except KeyboardInterrupt:
        status, message = 3, f"interrupted after {len(solve_s)} of {S} samples"
    except PlantBlowup as exc:
        status, message = 1, f"{exc} (after {len(solve_s)} of {S} samples)"
    done = len(rows_u)
    if status == 0 and any(failed):
        status = 1
        message = (f"{sum(failed)} of {S} solves failed (the shifted previous plan was "
                   "applied)")
    # the end row: the plant's state where the loop stopped, measured once more
    t_end = sim.t[-1]
    rows_t.append(t_end)
    rows_phase.append(rows_phase[-1] if rows_phase else names[0])
    rows_x.append(sim.x[:nu].copy())
    rows_y.append(_measured(sim.x, measure[min(g, total_steps)], nu)[:nu])
    rows_u.append(sim.x[nu:].copy() if sym.smoothing else
                  (rows_u[-1] if rows_u else np.zeros(sym.m)))
    rows_v.append(rows_v[-1] if rows_v else np.zeros(sym.m))

    open_sim, open_cost = None, None
    if replay and first is not None:
        open_sim, open_cost = _replay(plant, sym.smoothing, first, plan_grid[:done], process,
                                      ends_phase, Ts, mpc.mode)
    residuals = final_residuals(prep, names, sim, open_sim)

    m_user = len(sym.control_names)
    u_user = np.array(rows_u, float).reshape(len(rows_t), m_user)
    v_rows = np.array(rows_v, float).reshape(len(rows_t), sym.m) if sym.smoothing else None
    X_rows = np.array(rows_x)
    base = dict(timings or {})
    result = MpcResult(
        problem=sym.name, success=status == 0, status=status, message=message,
        mode=mpc.mode, sample_time=Ts, seed=seed, state_names=list(sym.state_names),
        control_names=list(sym.control_names), t=np.array(rows_t), phase=rows_phase,
        x=X_rows, x_measured=np.array(rows_y), u=u_user, v=v_rows,
        solve_s=np.array(solve_s, float), iterations=np.array(iters, int),
        converged=np.array(conv, bool), failed=np.array(failed, bool),
        closed_loop=sim.trajectory(), open_loop=None if open_sim is None else
        open_sim.trajectory(), first_plan=_plan_trajectory(first, nu, sym.smoothing),
        closed_loop_cost=float(sim.cost()), open_loop_cost=open_cost,
        final_residuals=residuals, first_solve_s=first_solve_s, method=controller.method,
        backend=prep.backend.name, integrator=plant.integrator,
        parameters=dict(plant.parameters), source=problem.source, problem_spec=problem)
    if prep.hard is not None:
        _constraint_results(result, prep, sim, open_sim)
    result.timings = {"load_s": base.get("load_s", 0.0),
                      "compile_s": base.get("compile_s", prep.compile_s) + controller.compile_s,
                      "solve_s": float(np.sum(solve_s))}
    result.phases = _phase_results(problem, result)
    result.wall_time_s = time.perf_counter() - started + result.timings["load_s"]
    return result


def plant_violations(hard, sim: _Sim, p: np.ndarray) -> list[dict]:
    """Every state bound's and path constraint's largest violation on the plant.

    g is evaluated at the plant's nodes (every step's start and the end of
    the last step; the sample times among them) with the plant's states and
    the controls applied on each step, the last node of a phase taking the
    phase's last applied control, exactly as section 6 places a solve's
    nodes.  A node where the loop switches phase counts for both phases.
    The model's parameters are used: a bound is the file's requirement, not
    the plant's.  Point constraints are not here: their |f| at the phase
    ends is ``final_residuals``.

    Returns
    -------
    list of dict
        Per constraint: name, kind, phase, max_violation and t_max_violation
        (None for a phase the run never reached).
    """
    nodes = hard.nodes
    X = np.asarray(sim.xs, float)
    U = np.asarray(sim.us, float).reshape(len(sim.us), -1)
    t = np.asarray(sim.t, float)
    steps = np.asarray(sim.phases, int)
    out = []
    for k, c in enumerate(nodes.constraints):
        if c.last_only:
            continue
        entry = {"name": c.name, "kind": c.kind, "phase": c.phase_name,
                 "max_violation": None, "t_max_violation": None}
        out.append(entry)
        idx = np.flatnonzero(steps == c.phase)
        if not idx.size:
            continue
        # contiguous runs of the phase's steps (one in either mode), each with its end node
        worst, at = 0.0, float(t[idx[0]])
        for run in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1):
            G = nodes.phase_values(c.phase, X[run[0]:run[-1] + 2], U[run], t[run[0]:run[-1] + 2],
                                   p)[0]
            g = np.real(np.asarray(G, float)[:, nodes.by_phase[c.phase].index(k)])
            first = getattr(c, "first_node", 0) if run[0] == 0 else 0
            v = np.asarray(c.violation(g), float)[first:]
            v = np.where(np.isfinite(v), v, np.inf)
            if v.size and float(v.max()) > worst:
                worst, at = float(v.max()), float(t[run[0] + first + int(np.argmax(v))])
        entry["max_violation"], entry["t_max_violation"] = worst, at
    return out


def _constraint_results(result: MpcResult, prep, sim: _Sim, open_sim) -> None:
    """Fill the result's constraint fields: the closed loop's and the replay's violations."""
    from ..constraints import state_bounds
    hard, p = prep.hard, prep.layout.p
    closed = plant_violations(hard, sim, p)
    opened = None if open_sim is None else plant_violations(hard, open_sim, p)

    def largest(entries):
        values = [e["max_violation"] for e in entries if e["max_violation"] is not None]
        return float(max(values, default=0.0))

    result.constraint_violation = largest(closed)
    result.open_loop_constraint_violation = None if opened is None else largest(opened)
    for i, e in enumerate(closed):
        e["open_loop"] = None if opened is None else opened[i]["max_violation"]
        e["open_loop_t"] = None if opened is None else opened[i]["t_max_violation"]
    result.constraints = closed
    result.constraint_state_bounds = state_bounds(prep.problem)
    result.constraint_tol = float(hard.tol)


def _measured(x: np.ndarray, noise: np.ndarray, nu: int) -> np.ndarray:
    y = x.copy()
    y[:nu] += noise
    return y


def _replay(plant: Plant, smoothing: bool, first, grid, process, ends_phase, Ts, mode):
    """The first plan applied open loop, with the closed loop's process noise."""
    sim = _Sim(plant, smoothing)
    g = 0
    try:
        for s, (j, _k, n_s, h) in enumerate(grid):
            pj = 0 if mode == "receding" else j
            for i in range(n_s):
                u = first.U[min(g + i, len(first.U) - 1)]
                sim.step(u, s * Ts + i * h, h, pj)
            g += n_s
            sim.disturb(process[s])
            if ends_phase(s, pj):
                sim.end_phase((s + 1) * Ts, pj)
    except (PlantBlowup, KeyboardInterrupt):
        return sim, float("inf")
    return sim, float(sim.cost())


def _plan_trajectory(plan, nu: int, smoothing: bool) -> Trajectory | None:
    if plan is None:
        return None
    per_x = getattr(plan, "per_x", None)
    if per_x is not None:  # every phase's nodes: a switch in two rows, x- and x+
        t, X, U, start = [], [], [], 0.0
        for Xi, Ui, Ti in zip(per_x, plan.per_phase, plan.durations):
            N = len(Ui)
            t.append(start + Ti / N * np.arange(N + 1))
            X.append(np.asarray(Xi, float))
            U.append(np.vstack([Ui, Ui[-1:]]))
            start += Ti
        X = np.vstack(X)
        return Trajectory(t=np.concatenate(t), x=X[:, :nu],
                          u=X[:, nu:] if smoothing else np.vstack(U))
    t = np.concatenate([[0.0], np.cumsum(plan.h)])
    X = np.asarray(plan.X, float)
    U = X[:, nu:] if smoothing else np.vstack([plan.U, plan.U[-1:]])
    return Trajectory(t=t, x=X[:, :nu], u=U)


def _phase_results(problem, result: MpcResult):
    """The phases the loop ran through (for the animation's phase label)."""
    from ..result import PhaseResult
    out, start = [], 0.0
    for ph, name in zip(problem.phases, problem.phase_names):
        out.append(PhaseResult(name=name, t_start=start, t_end=start + ph.duration,
                               steps=ph.steps))
        start += ph.duration
    if result.mode == "receding":
        out = [PhaseResult(name=out[0].name, t_start=0.0, t_end=float(result.t[-1]),
                           steps=problem.phases[0].steps)]
    return out


def final_residuals(prep, names: list[str], sim, open_sim) -> list[dict]:
    """Each point constraint's |f| at its phase end, closed loop and replay
    (phases neither run reached are left out)."""
    residuals = []
    for j, ph in enumerate(prep.compiled.phases):
        if ph.n_residual == 0 or (j not in sim.residuals and
                                  (open_sim is None or j not in open_sim.residuals)):
            continue
        residuals.append({"phase": names[j], "closed_loop": sim.residuals.get(j),
                          "open_loop": None if open_sim is None else open_sim.residuals.get(j)})
    return residuals
