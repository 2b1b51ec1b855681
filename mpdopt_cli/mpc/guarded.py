"""The closed loop of a problem with guarded phases (section 7 in section 8).

The plant's phase is the plant's own: a guarded phase ends where the plant's
guard crosses zero (:meth:`~mpdopt_cli.mpc.plant.Plant.advance_guarded`),
the reset is applied there and the plant goes on in the next phase; an
unguarded phase ends its file duration after its actual start.  Samples
stay at s Ts; a phase end inside a sample splits the sample's interval there,
and the loop ends where the plant's last phase ends (the last sample may be
shorter than Ts).

At every sample the controller solves the problem from the plant's actual
phase on (finished phases dropped, the first phase's reset already applied):
a guarded current phase keeps a duration decision whose bounds are the
file's ``duration_bounds`` less the time already spent in the phase (at
least :data:`MIN_LEFT`), and keeps its step count less the nominal steps
spent (at least 2); an unguarded current phase keeps its step length.  The
plan's controls are applied by time from the start of each phase: the
current phase's from the sample time, a later phase's from the plant's
actual switch, each phase's last control held past its planned end.

Shrinking mode only: the horizon ends with the plant's last phase.
"""

from __future__ import annotations

import copy
import math
import time

import numpy as np

from .. import api
from .controller import Controller, Plan, PlanFailed, failed as solve_failed
from .plant import Plant, PlantBlowup
from .result import MpcResult

#: Smallest remaining duration a guarded phase's bounds allow, seconds.
MIN_LEFT = 1e-3


class _State:
    """Where the plant is: its phase, that phase's actual start, the switches so far."""

    def __init__(self) -> None:
        self.phase = 0
        self.start = 0.0
        self.switches: list[float] = []
        self.done = False


def _plan_of(layout, result, steps, first: int, smoothing: bool) -> Plan:
    U, T = layout.split(result.w)
    states = result.x if not smoothing else np.hstack([result.x, result.u])
    rows, start = [], 0
    for N in steps:
        rows.append(states[start:start + N])
        start += N + 1
    T = np.asarray(T, float).reshape(-1)
    h = np.concatenate([np.full(N, T[i] / N) for i, N in enumerate(steps)])
    plan = Plan(U=np.concatenate(U), X=np.vstack(rows + [states[-1:]]), h=h,
                constraint_state=getattr(result, "constraint_state", None), result=result)
    plan.first = first
    plan.per_phase = [np.asarray(u, float) for u in U]
    plan.durations = [float(v) for v in T]
    return plan


def _control(plan: Plan, phase: int, since: float, t_anchor: float):
    """(the plan's control of ``phase`` at ``since`` s after its anchor, the next change's time)."""
    U = plan.per_phase[phase - plan.first]
    T = plan.durations[phase - plan.first]
    N = len(U)
    h = T / N
    k = int(math.floor(since / h + 1e-9))
    if k >= N:
        return U[-1], math.inf
    return U[k], t_anchor + (k + 1) * h


def _advance(sim, st: _State, plan: Plan, anchors: dict[int, float], t: float, t_to: float,
             plant: Plant, problem) -> float:
    """Run the plant from ``t`` to ``t_to`` (or its end) under ``plan``; returns where it stopped."""
    durations = [ph.duration for ph in problem.phases]
    P = len(durations)
    while t < t_to - 1e-12 and not st.done:
        j = st.phase
        anchor = anchors.setdefault(j, st.start)
        u, change = _control(plan, j, t - anchor, anchor)
        stop = min(t_to, change)
        if not plant.guarded(j):
            stop = min(stop, st.start + durations[j])
        hit = sim.step_guarded(u, t, stop - t, j)
        t = stop if hit is None else hit
        ended = hit is not None or (not plant.guarded(j) and
                                    t >= st.start + durations[j] - 1e-12)
        if ended:
            sim.end_phase(t, j)
            if j == P - 1:
                st.done = True
            else:
                if hit is not None:
                    st.switches.append(hit)
                sim.x = plant.reset(sim.x, t, j + 1)
                sim.xs[-1] = sim.x.copy()
                st.phase, st.start = j + 1, t
    return t


def _horizon(controller: Controller, problem, st: _State, t_s: float, warm: Plan | None):
    """(steps, durations, duration bounds) of the problem solved at ``t_s``."""
    j = st.phase
    ph = problem.phases[j]
    e = t_s - st.start
    steps = [ph.steps for ph in problem.phases[j:]]
    durations = [ph.duration for ph in problem.phases[j:]]
    bounds = [tuple(ph.duration_bounds) if ph.duration_bounds is not None else (d, d)
              for ph, d in zip(problem.phases[j:], durations)]
    if ph.guard is not None:
        lo, hi = ph.duration_bounds
        lo, hi = max(lo - e, MIN_LEFT), max(hi - e, 2 * MIN_LEFT)
        guess = ph.duration - e
        if warm is not None and warm.first == j:
            guess = warm.durations[0] - (t_s - warm.t0)
        steps[0] = max(2, ph.steps - int(round(e * ph.steps / ph.duration)))
        durations[0] = float(np.clip(guess, lo, hi))
        bounds[0] = (lo, hi)
    else:
        h = ph.duration / ph.steps
        left = ph.duration - e
        steps[0] = max(1, int(round(left / h)))
        durations[0] = left
        bounds[0] = (left, left)
    return steps, durations, bounds


def _solve(controller: Controller, problem, st: _State, y, t_s: float, warm: Plan | None,
           max_iter: int):
    j = st.phase
    steps, durations, bounds = _horizon(controller, problem, st, t_s, warm)
    base = controller.preps[j]
    layout = base.layout.restart(x0=np.asarray(y, float), t0=float(t_s), steps=steps,
                                 durations=durations, duration_bounds=bounds)
    prep = copy.copy(base)
    prep.layout = layout
    init = None
    if warm is not None:
        U = []
        for i, N in enumerate(steps):
            src = warm.per_phase[j + i - warm.first] if j + i - warm.first < len(
                warm.per_phase) else warm.per_phase[-1]
            idx = np.minimum(np.arange(N) + max(0, len(src) - N), len(src) - 1)
            U.append(src[idx])
        init = layout.join(U, np.asarray(durations, float))
    result = api.solve(prep, init=init, max_iter=max_iter)
    if result.status == 3 and "interrupt" in result.message:
        raise KeyboardInterrupt
    if solve_failed(result):
        return None, result
    plan = _plan_of(layout, result, steps, j, controller.smoothing)
    plan.t0 = t_s
    return plan, result


def run_guarded(problem, prep, *, seed, max_iter, progress, replay, timings,
                started) -> MpcResult:
    """:func:`~mpdopt_cli.mpc.loop.run_mpc` for a problem with guarded phases."""
    from .loop import _Sim, _constraint_results, _measured, _phase_results

    mpc = problem.mpc
    seed = mpc.plant.seed if seed is None else int(seed)
    P = len(problem.phases)
    plant = Plant(prep, problem)
    controller = Controller(prep, problem, list(range(P)), max_iter=max_iter)
    sym = prep.compiled.symbolic
    nu, names = plant.n_user, list(problem.phase_names)
    Ts = mpc.sample_time
    # the longest the loop can run: every guarded phase at its upper bound
    longest = sum(ph.duration_bounds[1] if ph.guard is not None else ph.duration
                  for ph in problem.phases)
    S_max = int(math.ceil(longest / Ts)) + 1
    sigma_p = np.array([mpc.plant.process_noise.get(s, 0.0) for s in sym.state_names])
    sigma_m = np.array([mpc.plant.measurement_noise.get(s, 0.0) for s in sym.state_names])
    rng = np.random.default_rng(seed)
    process = rng.standard_normal((S_max, nu)) * (sigma_p * math.sqrt(Ts))
    measure = rng.standard_normal((S_max + 1, nu)) * sigma_m

    sim, st = _Sim(plant, sym.smoothing), _State()
    rows_t, rows_phase, rows_x, rows_y, rows_u = [], [], [], [], []
    solve_s, iters, conv, failed = [], [], [], []
    plan = first = None
    first_solve_s = 0.0
    status, message = 0, ""
    s, t = 0, 0.0
    try:
        while not st.done and s < S_max:
            t_s = t
            y = sim.x.copy()
            y[:nu] += measure[s]
            tic = time.perf_counter()
            new, res = _solve(controller, problem, st, y, t_s, plan,
                              problem.solver.max_iter if s == 0 else controller.max_iter)
            dt = time.perf_counter() - tic
            if new is None:
                if plan is None:
                    raise PlanFailed(f"the first plan failed: {res.message}")
            else:
                plan = new
            if first is None:
                first, first_solve_s = plan, dt
            rows_t.append(t_s)
            rows_phase.append(names[st.phase])
            rows_x.append(sim.x[:nu].copy())
            rows_y.append(y[:nu].copy())
            solve_s.append(dt)
            iters.append(int(res.nit))
            conv.append(bool(res.success))
            failed.append(solve_failed(res))
            n_before = len(sim.us)
            anchors = {plan.first: t_s} if new is not None else getattr(plan, "anchors", {})
            plan.anchors = anchors
            t = _advance(sim, st, plan, anchors, t_s, (s + 1) * Ts, plant, problem)
            rows_u.append(sim.x[nu:].copy() if sym.smoothing else sim.us[n_before])
            if not st.done:
                sim.disturb(process[s])
            s += 1
            if progress is not None:
                progress(s, S_max, t_s, dt, int(res.nit), bool(res.success))
        if not st.done:
            status, message = 1, (f"phase '{names[st.phase]}' did not end within its "
                                  "duration bounds on the plant")
    except KeyboardInterrupt:
        status, message = 3, f"interrupted after {len(solve_s)} samples"
    except PlantBlowup as exc:
        status, message = 1, f"{exc} (after {len(solve_s)} samples)"
    if status == 0:
        message = f"the loop ran to its end ({s} samples)"
        if any(failed):
            status = 1
            message = (f"{sum(failed)} of {s} solves failed (the shifted previous plan was "
                       "applied)")
    rows_t.append(sim.t[-1])
    rows_phase.append(names[st.phase])
    rows_x.append(sim.x[:nu].copy())
    rows_y.append(_measured(sim.x, measure[min(s, S_max)], nu)[:nu])
    rows_u.append(sim.x[nu:].copy() if sym.smoothing else
                  (rows_u[-1] if rows_u else np.zeros(sym.m)))

    open_sim, open_cost = None, None
    if replay and first is not None:
        open_sim, ost = _Sim(plant, sym.smoothing), _State()
        try:
            t_o, anchors, k = 0.0, {0: 0.0}, 0
            while not ost.done and k < S_max:
                t_o = _advance(open_sim, ost, first, anchors, t_o, (k + 1) * Ts, plant, problem)
                if not ost.done:
                    open_sim.disturb(process[k])
                k += 1
            open_cost = float(open_sim.cost()) if ost.done else float("inf")
        except (PlantBlowup, KeyboardInterrupt):
            open_cost = float("inf")
    from .loop import _plan_trajectory, final_residuals
    residuals = final_residuals(prep, names, sim, open_sim)
    m_user = len(sym.control_names)
    u_user = np.array(rows_u, float)
    v_rows = None
    if sym.smoothing:
        v_rows = u_user
    u_user = u_user.reshape(len(rows_t), -1)[:, :m_user] if u_user.size else \
        np.zeros((len(rows_t), m_user))
    result = MpcResult(
        problem=sym.name, success=status == 0, status=status, message=message,
        mode=mpc.mode, sample_time=Ts, seed=seed, state_names=list(sym.state_names),
        control_names=list(sym.control_names), t=np.array(rows_t), phase=rows_phase,
        x=np.array(rows_x), x_measured=np.array(rows_y), u=u_user, v=v_rows,
        solve_s=np.array(solve_s, float), iterations=np.array(iters, int),
        converged=np.array(conv, bool), failed=np.array(failed, bool),
        closed_loop=sim.trajectory(), open_loop=None if open_sim is None else
        open_sim.trajectory(), first_plan=_plan_trajectory(first, nu, sym.smoothing),
        closed_loop_cost=float(sim.cost()), open_loop_cost=open_cost,
        final_residuals=residuals, first_solve_s=first_solve_s, method=controller.method,
        backend=prep.backend.name, integrator=plant.integrator,
        parameters=dict(plant.parameters), source=problem.source, problem_spec=problem,
        switch_times=list(st.switches))
    if prep.hard is not None:
        _constraint_results(result, prep, sim, open_sim)
    base = dict(timings or {})
    result.timings = {"load_s": base.get("load_s", 0.0),
                      "compile_s": base.get("compile_s", prep.compile_s) + controller.compile_s,
                      "solve_s": float(np.sum(solve_s))}
    result.phases = _phase_results(problem, result)
    result.wall_time_s = time.perf_counter() - started + result.timings["load_s"]
    return result
