"""The closed loop of a problem whose phase ends are decisions (sections 5 and 7 in section 8).

A phase's end is a decision when its duration is optimised: by a guard
(section 7: the PLANT decides, the phase ends where the plant's guard
crosses zero, :meth:`~mpdopt_cli.mpc.plant.Plant.advance_guarded`, the reset
applied there) or by ``optimize_duration = true`` (section 5: the CONTROLLER
decides, a commanded switch: the plant switches when the latest plan says
the phase ends).  A fixed phase ends its duration after its actual start.
The plant's phase is the plant's own; samples stay at s Ts, a switch inside
a sample splits the sample's interval there.

At every sample the controller solves from the plant's phase on (finished
phases dropped, the phase's reset already applied), t absolute:

* the current phase, when its end is a decision, keeps a remaining-duration
  decision whose bounds are the file's ``duration_bounds`` less the time
  already spent in the phase (at least :data:`MIN_LEFT`), and its step
  count in proportion to the part of the phase the previous plan had left
  (at least 2); a fixed current phase keeps its step length with what
  remains (shrinking) or its whole file duration from t_s (receding);
* later phases as in the file, their durations decisions when they are;
* shrinking mode with a ``horizon``: what remains sums to horizon - t_s.

In receding mode the problem is the file's from the plant's phase on,
started at t_s: a fixed phase is its file duration from t_s, so the plant
leaves it only where a sample is longer than it, and the last phase ends
only by its guard (otherwise its end recedes, its duration, optimised or
not, the file's from t_s); the loop runs ``[mpc] duration``.  In shrinking mode
the loop ends where the plant's last phase ends.

The plan's controls are applied by time from the start of each phase: the
current phase's from the sample time, a later phase's from the plant's
actual switch, each phase's last control held past its planned end.  With
``feedback = true`` and gains in the plan (method ddp), u = U_k + K_k (y -
X_k) on the steps of the phase the sample started in, y measured at each
step's start, unless that phase ends by its guard (the gains hold the
plan's durations, and the plant's crossing is not the plan's: see
:class:`_Feedback`); after a plant switch within a sample the plan's controls are
applied as they are (the gains and states of the next phase are the plan's
from its planned switch, not the plant's).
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

#: Smallest remaining duration a decided phase's bounds allow, seconds.
MIN_LEFT = 1e-3
#: A planned end this close (seconds) after the plant's time is reached.
SNAP = 1e-9


def decided_ends(problem) -> list[str | None]:
    """Per phase: "guard" (the plant's crossing), "switch" (the plan's time) or None (fixed)."""
    return ["guard" if getattr(ph, "guard", None) is not None else
            "switch" if ph.optimize_duration else None for ph in problem.phases]


def has_decided_end(problem) -> bool:
    """Whether any phase's end is a decision (a guard or an optimised duration)."""
    return any(k is not None for k in decided_ends(problem))


class _State:
    """Where the plant is: its phase, that phase's actual start, the switches so far."""

    def __init__(self) -> None:
        self.phase = 0
        self.start = 0.0
        self.switches: list[float] = []
        self.kinds: list[str] = []
        #: (phase, start, end) of every phase the plant ended.
        self.ended: list[tuple[int, float, float]] = []
        self.done = False


def _plan_of(layout, result, steps, first: int, smoothing: bool, t0: float) -> Plan:
    U, T = layout.split(result.w)
    states = result.x if not smoothing else np.hstack([result.x, result.u])
    rows, per_x, start = [], [], 0
    for N in steps:
        rows.append(states[start:start + N])
        per_x.append(states[start:start + N + 1])
        start += N + 1
    T = np.asarray(T, float).reshape(-1)
    h = np.concatenate([np.full(N, T[i] / N) for i, N in enumerate(steps)])
    gains = getattr(result, "gains", None)
    plan = Plan(U=np.concatenate(U), X=np.vstack(rows + [states[-1:]]), h=h,
                gains=np.concatenate([np.asarray(g, float) for g in gains]) if gains else None,
                constraint_state=getattr(result, "constraint_state", None), result=result)
    plan.first = first
    plan.t0 = t0
    plan.per_phase = [np.asarray(u, float) for u in U]
    plan.per_x = per_x
    plan.per_gains = None if not gains else [np.asarray(g, float) for g in gains]
    plan.durations = [float(v) for v in T]
    return plan


def _control(plan: Plan, phase: int, since: float, t_anchor: float):
    """The plan's control of ``phase`` at ``since`` s after its anchor.

    Returns (the control, its step k, the time of the next change).
    """
    U = plan.per_phase[phase - plan.first]
    N = len(U)
    h = plan.durations[phase - plan.first] / N
    k = int(math.floor(since / h + 1e-9))
    if k >= N:
        return U[-1], N, math.inf
    return U[k], k, t_anchor + (k + 1) * h


class _Feedback:
    """u = U_k + K_k (y - X_k) on the sample's own phase (see the module's docstring)."""

    def __init__(self, sym, sigma_m: np.ndarray, seed: int,
                 ends: list[str | None] | None = None) -> None:
        # ddp's gains on the states hold every phase's duration at the plan's
        # (the durations' columns of its gains are left out): right where the
        # plan's switch time is the plant's (a fixed phase, a commanded
        # switch), not in a guarded phase, whose end the plant's crossing
        # decides: there they drive the state to the plan's switch point at
        # the plan's switch time, against the crossing that re-planning moves
        self.guarded = [k == "guard" for k in (ends or [])]
        self.lower, self.upper = sym.control_lower, sym.control_upper
        self.bounded = not sym.smoothing and bool(np.isfinite(self.lower).any()
                                                  or np.isfinite(self.upper).any())
        self.sigma = sigma_m
        # the measurements between samples: a stream of their own, so the
        # samples' noise (and the replay's) is that of the loop without gains
        self.rng = np.random.default_rng([seed, 1])
        self.nu = len(sigma_m)
        self.y0 = None  # the sample's own measurement (its first step)
        self.t0 = None

    def apply(self, plan: Plan, u, k: int, x: np.ndarray, t: float, phase: int):
        if plan.per_gains is None or phase != plan.first or k >= len(plan.per_gains[0]) \
                or (phase < len(self.guarded) and self.guarded[phase]):
            return u
        if self.t0 is not None and abs(t - self.t0) <= SNAP:
            y = self.y0
        else:
            y = x.copy()
            y[:self.nu] += self.rng.standard_normal(self.nu) * self.sigma
        u = u + plan.per_gains[0][k] @ (y - plan.per_x[0][k])
        return np.clip(u, self.lower, self.upper) if self.bounded else u


def _advance(sim, plant_at: _State, plan: Plan, anchors: dict[int, float], t: float, t_to: float,
             plant: Plant, ends: list[str | None], receding: bool, feedback=None) -> float:
    """Run the plant from ``t`` to ``t_to`` (or its end) under ``plan``.

    Returns (where it stopped, the first control applied).
    """
    P = len(ends)
    first_u = None
    while t < t_to - 1e-12 and not plant_at.done:
        j = plant_at.phase
        anchor = anchors.setdefault(j, plant_at.start)
        u, k, change = _control(plan, j, t - anchor, anchor)
        if feedback is not None:
            u = feedback.apply(plan, u, k, sim.x, t, j)
        if first_u is None:
            first_u = np.array(u, float)
        if ends[j] == "guard" or (receding and j == P - 1):
            end = math.inf  # the plant's guard decides; a receding horizon's last phase recedes
        else:  # the plan's end of the phase: the commanded switch, or a fixed duration
            end = anchor + plan.durations[j - plan.first]
        stop = min(t_to, change, end)
        hit = sim.step_guarded(u, t, stop - t, j)
        t = stop if hit is None else hit
        if hit is not None or t >= end - SNAP:
            sim.end_phase(t, j)
            plant_at.ended.append((j, plant_at.start, t))
            if j == P - 1:
                plant_at.done = True
            else:
                if ends[j] is not None:
                    plant_at.switches.append(t)
                    plant_at.kinds.append("guard" if hit is not None else "switch")
                sim.jump(plant.reset(sim.x, t, j + 1))
                plant_at.phase, plant_at.start = j + 1, t
    return t, first_u


def _horizon(problem, plant_at: _State, t_s: float, warm: Plan | None, receding: bool):
    """(steps, durations, duration bounds, horizon) of the problem solved at ``t_s``."""
    j = plant_at.phase
    phases = problem.phases[j:]
    ends = decided_ends(problem)[j:]
    e = t_s - plant_at.start
    steps = [ph.steps for ph in phases]
    durations = [ph.duration for ph in phases]
    bounds = [tuple(ph.duration_bounds) if ph.duration_bounds is not None else (d, d)
              for ph, d in zip(phases, durations)]
    if warm is not None:  # later phases: the previous plan's decisions as the guess
        for i in range(1, len(phases)):
            if ends[i] is not None and 0 <= j + i - warm.first < len(warm.durations):
                lo, hi = bounds[i]
                durations[i] = float(np.clip(warm.durations[j + i - warm.first], lo, hi))
    ph = phases[0]
    last = len(phases) == 1
    if receding and last and ends[0] != "guard":
        # the problem as written from t_s: the horizon's end recedes
        if ends[0] is not None and warm is not None and warm.first == j:
            lo, hi = bounds[0]
            durations[0] = float(np.clip(warm.durations[0], lo, hi))
    elif ends[0] is not None:
        lo, hi = ph.duration_bounds
        lo, hi = max(lo - e, MIN_LEFT), max(hi - e, 2 * MIN_LEFT)
        guess = ph.duration - e
        if warm is not None and warm.first == j:
            guess = warm.durations[0] - (t_s - warm.t0)
        durations[0] = float(np.clip(guess, lo, hi))
        # the steps in proportion to what the phase has left (of e + the guess)
        steps[0] = max(2, ph.steps - int(round(e * ph.steps / (e + durations[0]))))
        bounds[0] = (lo, hi)
    elif not receding:
        h = ph.duration / ph.steps
        left = plant_at.start + ph.duration - t_s
        steps[0] = max(1, int(round(left / h)))
        durations[0] = left
        bounds[0] = (left, left)
    horizon = None
    if problem.horizon is not None and not receding:
        horizon = float(problem.horizon) - t_s
        _fit(bounds, durations, ends, horizon)
    return steps, durations, bounds, horizon


def _fit(bounds: list, durations: list, ends: list, horizon: float) -> None:
    """Duration bounds of the decided phases that can sum to what is left of the horizon.

    The plant may end a phase later than the file's bounds let a plan end it
    (a guard crossed late behind a model mismatch; a phase already past its
    upper bound), so the lower bounds of the phases still ahead can sum past
    the remaining horizon, or the upper ones fall short of it, and no plan
    could meet them.  Then they are scaled, all by one factor, just enough to
    hold it: the loop plans the best motion the time left allows instead of
    stopping.  In place; nothing changes while the file's bounds fit.
    """
    free = [i for i, end in enumerate(ends) if end is not None]
    room = horizon - sum(durations[i] for i, end in enumerate(ends) if end is None)
    if not free or room <= 0.0:
        return
    lo = sum(bounds[i][0] for i in free)
    hi = sum(bounds[i][1] for i in free)
    if lo > room:
        f = room / lo * (1.0 - 1e-9)
        for i in free:
            bounds[i] = (bounds[i][0] * f, max(bounds[i][1], bounds[i][0] * f))
    elif hi < room:
        f = room / hi * (1.0 + 1e-9)
        for i in free:
            bounds[i] = (bounds[i][0], bounds[i][1] * f)
    else:
        return
    for i in free:
        durations[i] = float(np.clip(durations[i], *bounds[i]))


def _resampled(warm: Plan, phase: int, N: int, T: float, offset: float) -> np.ndarray:
    """The previous plan's controls of ``phase`` on N steps of T/N from ``offset`` in its clock."""
    i = phase - warm.first
    src = warm.per_phase[min(i, len(warm.per_phase) - 1)]
    h_old = warm.durations[min(i, len(warm.durations) - 1)] / len(src)
    mid = offset + (np.arange(N) + 0.5) * (T / N)
    idx = np.clip(np.floor(mid / h_old).astype(int), 0, len(src) - 1)
    return src[idx]


def _solve(controller: Controller, problem, plant_at: _State, y, t_s: float, warm: Plan | None,
           max_iter: int, receding: bool):
    j = plant_at.phase
    steps, durations, bounds, horizon = _horizon(problem, plant_at, t_s, warm, receding)
    base = controller.prep_for(j, [y, _phase_start(warm, j)])
    layout = base.layout.restart(x0=np.asarray(y, float), t0=float(t_s), steps=steps,
                                 durations=durations, duration_bounds=bounds, horizon=horizon)
    prep = copy.copy(base)
    prep.layout = layout
    init = None
    if warm is not None:
        U = []
        for i, N in enumerate(steps):
            if i == 0 and warm.first <= j:  # the current phase, by time since its anchor
                anchor = getattr(warm, "anchors", {}).get(j, warm.t0 if warm.first == j
                                                          else plant_at.start)
                offset = t_s - anchor
            else:
                offset = 0.0
            U.append(_resampled(warm, j + i, N, durations[i], offset))
        init = layout.join(U, np.asarray(durations, float))
    result = api.solve(prep, init=init, max_iter=max_iter)
    if result.cause == "interrupted":
        raise KeyboardInterrupt
    if solve_failed(result):
        return None, result
    return _plan_of(layout, result, steps, j, controller.smoothing, t_s), result


def _phase_start(plan: Plan | None, j: int):
    """The plan's state at the start of phase ``j`` (after its reset), or None."""
    if plan is None or not plan.first <= j < plan.first + len(plan.per_x):
        return None
    return plan.per_x[j - plan.first][0]


def _noise(sym, mpc, seed: int, samples: int, nu: int):
    sigma_p = np.array([mpc.plant.process_noise.get(s, 0.0) for s in sym.state_names])
    sigma_m = np.array([mpc.plant.measurement_noise.get(s, 0.0) for s in sym.state_names])
    rng = np.random.default_rng(seed)
    process = rng.standard_normal((samples, nu)) * (sigma_p * math.sqrt(mpc.sample_time))
    measure = rng.standard_normal((samples + 1, nu)) * sigma_m
    return process, measure, sigma_m


def run_switched(problem, prep, *, seed, max_iter, progress, replay, timings,
                 started) -> MpcResult:
    """:func:`~mpdopt_cli.mpc.loop.run_mpc` for a problem with a decided phase end."""
    from .loop import (_Sim, _constraint_results, _measured, _plan_trajectory,
                       final_residuals)

    mpc = problem.mpc
    receding = mpc.mode == "receding"
    seed = mpc.plant.seed if seed is None else int(seed)
    P = len(problem.phases)
    ends = decided_ends(problem)
    plant = Plant(prep, problem)
    controller = Controller(prep, problem, list(range(P)), max_iter=max_iter)
    sym = prep.compiled.symbolic
    nu, names = plant.n_user, list(problem.phase_names)
    Ts = mpc.sample_time
    if receding:
        duration = (math.fsum(ph.duration for ph in problem.phases) if mpc.duration is None
                    else mpc.duration)
        S_max = int(round(duration / Ts))
    else:
        # the longest the loop can run: every decided phase at its upper bound
        longest = sum(ph.duration_bounds[1] if k is not None else ph.duration
                      for ph, k in zip(problem.phases, ends))
        if problem.horizon is not None:
            longest = min(longest, float(problem.horizon))
        S_max = int(math.ceil(longest / Ts * (1 - 1e-12))) + 1
    process, measure, sigma_m = _noise(sym, mpc, seed, S_max, nu)
    feedback = _Feedback(sym, sigma_m, seed, ends) if controller.feedback else None

    sim, plant_at = _Sim(plant, sym.smoothing), _State()
    rows_t, rows_phase, rows_x, rows_y, rows_u, rows_v = [], [], [], [], [], []
    solve_s, iters, conv, failed = [], [], [], []
    plan = first = None
    first_solve_s = 0.0
    status, message = 0, ""
    s, t = 0, 0.0
    try:
        while not plant_at.done and s < S_max:
            t_s = t
            y = sim.x.copy()
            y[:nu] += measure[s]
            # a suffix the file's x0 could not start is built now, outside the solve's time
            controller.prep_for(plant_at.phase, [y, _phase_start(plan, plant_at.phase)])
            tic = time.perf_counter()
            new, res = _solve(controller, problem, plant_at, y, t_s, plan,
                              problem.solver.max_iter if s == 0 else controller.max_iter,
                              receding)
            dt = time.perf_counter() - tic
            if new is None:
                if plan is None:
                    raise PlanFailed(f"the first plan failed: {res.message}")
            else:
                plan = new
                plan.anchors = {plan.first: t_s}
            if first is None:
                first, first_solve_s = plan, dt
            rows_t.append(t_s)
            rows_phase.append(names[plant_at.phase])
            rows_x.append(sim.x[:nu].copy())
            rows_y.append(y[:nu].copy())
            u_state = sim.x[nu:].copy()  # with smoothing the controls are states
            solve_s.append(dt)
            iters.append(int(res.nit))
            conv.append(bool(res.success))
            failed.append(solve_failed(res))
            if feedback is not None:
                feedback.y0, feedback.t0 = y, t_s
            t, u0 = _advance(sim, plant_at, plan, plan.anchors, t_s, (s + 1) * Ts, plant, ends,
                             receding, feedback)
            rows_u.append(u_state if sym.smoothing else u0)
            rows_v.append(u0)
            if not plant_at.done:
                sim.disturb(process[s])
            s += 1
            if progress is not None:
                progress(s, S_max, t_s, dt, int(res.nit), bool(res.success))
        if not plant_at.done and not receding:
            status, message = 1, (f"phase '{names[plant_at.phase]}' did not end within its "
                                  "duration bounds on the plant")
    except KeyboardInterrupt:
        status, message = 3, f"interrupted after {len(solve_s)} samples"
    except PlantBlowup as exc:
        status, message = 1, f"{exc} (after {len(solve_s)} samples)"
    if receding and not plant_at.done and sim.last_u is not None:
        sim.end_phase(sim.t[-1], plant_at.phase)  # the point cost where the loop stops
    if status == 0:
        message = f"the loop ran to its end ({s} samples)"
        if any(failed):
            status = 1
            message = (f"{sum(failed)} of {s} solves failed (the shifted previous plan was "
                       "applied)")
    rows_t.append(sim.t[-1])
    rows_phase.append(names[plant_at.phase])
    rows_x.append(sim.x[:nu].copy())
    rows_y.append(_measured(sim.x, measure[min(s, S_max)], nu)[:nu])
    rows_u.append(sim.x[nu:].copy() if sym.smoothing else
                  (rows_u[-1] if rows_u else np.zeros(sym.m)))
    rows_v.append(rows_v[-1] if rows_v else np.zeros(sym.m))

    open_sim, open_cost, ost = None, None, None
    if replay and first is not None:
        open_sim, ost = _Sim(plant, sym.smoothing), _State()
        try:
            t_o, anchors, k = 0.0, {0: 0.0}, 0
            while not ost.done and k < S_max:
                t_o, _ = _advance(open_sim, ost, first, anchors, t_o, (k + 1) * Ts, plant, ends,
                                  receding)
                if not ost.done:
                    open_sim.disturb(process[k])
                k += 1
            if receding and not ost.done:
                open_sim.end_phase(open_sim.t[-1], ost.phase)
            open_cost = float(open_sim.cost()) if ost.done or receding else float("inf")
        except (PlantBlowup, KeyboardInterrupt):
            open_cost = float("inf")
    residuals = final_residuals(prep, names, sim, open_sim)
    m_user = len(sym.control_names)
    u_rows = np.array(rows_u, float).reshape(len(rows_t), m_user)
    v_rows = np.array(rows_v, float).reshape(len(rows_t), sym.m) if sym.smoothing else None
    result = MpcResult(
        problem=sym.name, success=status == 0, status=status, message=message,
        mode=mpc.mode, sample_time=Ts, seed=seed, state_names=list(sym.state_names),
        control_names=list(sym.control_names), t=np.array(rows_t), phase=rows_phase,
        x=np.array(rows_x), x_measured=np.array(rows_y), u=u_rows, v=v_rows,
        solve_s=np.array(solve_s, float), iterations=np.array(iters, int),
        converged=np.array(conv, bool), failed=np.array(failed, bool),
        closed_loop=sim.trajectory(), open_loop=None if open_sim is None else
        open_sim.trajectory(), first_plan=_plan_trajectory(first, nu, sym.smoothing),
        closed_loop_cost=float(sim.cost()), open_loop_cost=open_cost,
        final_residuals=residuals, first_solve_s=first_solve_s, method=controller.method,
        backend=prep.backend.name, integrator=plant.integrator,
        parameters=dict(plant.parameters), source=problem.source, problem_spec=problem,
        switch_times=list(plant_at.switches), switch_kinds=list(plant_at.kinds),
        open_loop_switch_times=None if ost is None else list(ost.switches))
    if prep.hard is not None:
        _constraint_results(result, prep, sim, open_sim)
    base = dict(timings or {})
    result.timings = {"load_s": base.get("load_s", 0.0),
                      "compile_s": base.get("compile_s", prep.compile_s) + controller.compile_s,
                      "solve_s": float(np.sum(solve_s))}
    result.phases = _plant_phases(problem, plant_at, float(sim.t[-1]))
    result.wall_time_s = time.perf_counter() - started + result.timings["load_s"]
    return result


def _plant_phases(problem, plant_at: _State, t_end: float):
    """The phases the plant ran through, with its own switch times."""
    from ..result import PhaseResult
    names = problem.phase_names
    out = [PhaseResult(name=names[j], t_start=a, t_end=b, steps=problem.phases[j].steps)
           for j, a, b in plant_at.ended]
    if not plant_at.done:
        out.append(PhaseResult(name=names[plant_at.phase], t_start=plant_at.start, t_end=t_end,
                               steps=problem.phases[plant_at.phase].steps))
    return out
