"""The controller of a closed loop: re-plan every sample from the measured state.

Every problem the loop solves is compiled before the loop: the remaining
horizon, the start state and the start time are run-time inputs of a
:meth:`~mpdopt_cli.backends.layout.Layout.restart` of an already compiled
layout, so nothing is generated or compiled inside the loop.  The one
exception: a later phase suffix whose start the file's initial state cannot
be (it violates a constraint of that phase that no decision changes) is
prepared from the plant's state when the loop reaches it, outside the
sample's solve time (:meth:`Controller.prep_for`).

* Shrinking mode: the problem restricted to [t_s, end].  Finished phases are
  dropped (one prepared problem per phase suffix, built up front) and the
  current phase keeps its step h_i with its remaining step count.
* Receding mode: the problem as written, started at t_s (``t`` in every
  expression is then the absolute time).

Warm start: the previous plan shifted by Ts, its last control repeated.  A
solve that fails (a non-finite trajectory) is counted and the shifted
previous plan is applied instead.  In shrinking mode a warm-started solve
that ends above the previous sample's J is solved again from the cold start
and the lower J kept (:data:`COLD_RETRY`).  Where the previous solve left feedback
gains (method ddp), a second candidate is the shifted plan rolled out on the
model from the measured state with them, u_k = U_k + K_k (x_k - X_k): through
an unstable stretch the open-loop controls drift far from the plan within a
few steps, the fed-back ones stay near it; but right after a mismatch the
gains can be large and the rollout worse.  So J of both is evaluated on the
restarted layout and the solve starts from the lower (the open-loop one on a
tie, and always without gains: the loop is then as before).  Off by default
(:data:`WARM_FEEDBACK`): a lower J to start from is not a better sample's
plan on every problem (on the rover of rover-upright-smooth.toml against a
heavier arm, the loop then ends further from upright with the lifted end
penalty at 1e3, nearer with it at 1e6 or 1e2).

Hard constraints (section 6): every sample's solve enforces them on its own
restarted grid (the same generated node functions, by
:meth:`~mpdopt_cli.constraints.HardConstraints.on`), with the
augmented-Lagrangian outer loop inside the sample's ``max_iter``.  The
controls are warm-started from the shifted plan.  In receding mode the
multipliers and penalties are too (shifted like the controls, through
``init=Result``, the only way the API takes them: on the same grid); in
shrinking mode every sample's grid is another, and they start afresh.  A solve that ends
with a finite trajectory but a violation above ``constraint_tol`` is not
converged, not failed: its plan is applied.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from .. import api
from ..backends.tableau import RK4
from ..errors import ProblemError, SolverError


@dataclass
class Plan:
    """A plan on the step grid from its start time.

    Attributes
    ----------
    U : ndarray, shape (K, m)
        The model's inputs held on each step.
    X : ndarray, shape (K + 1, n)
        The model's planned states at each step's start, and at the end.
    h : ndarray, shape (K,)
        Each step's length, seconds.
    gains : ndarray, shape (K, m, n) or None
        Feedback gains u = U_k + K_k (x - X_k) of each step (method ddp).
    constraint_state : Multipliers or None
        The hard constraints' multipliers and penalties the solve ended with.
    result : Result or None
        The solve it came from (the rows a multiplier warm start is laid on).
    """

    U: np.ndarray
    X: np.ndarray
    h: np.ndarray
    gains: np.ndarray | None = None
    constraint_state: object = None
    result: object = None

    def shifted(self, k: int) -> "Plan":
        """The plan ``k`` steps later: the first k dropped, the last repeated k times."""
        if k <= 0:
            return self

        def shift(a: np.ndarray, last: np.ndarray) -> np.ndarray:
            if k >= len(a):
                return np.repeat(last[None], len(a), axis=0)
            return np.concatenate([a[k:], np.repeat(last[None], k, axis=0)])

        state = self.constraint_state
        if state is not None:  # node multipliers shift like the controls; a point's stays
            state = state.copy()
            state.lam = [lam if len(lam) < 2 else shift(lam, lam[-1]) for lam in state.lam]
        return Plan(U=shift(self.U, self.U[-1]),
                    X=np.vstack([shift(self.X[:-1], self.X[-1]), self.X[-1:]]),
                    h=shift(self.h, self.h[-1]),
                    gains=None if self.gains is None else shift(self.gains, self.gains[-1]),
                    constraint_state=state, result=self.result)


#: Receding mode with hard constraints: start each sample's multipliers and
#: penalties from the previous sample's, shifted like the controls.
WARM_MULTIPLIERS = True

#: With the previous solve's gains: also try the feedback rollout of the
#: shifted plan as the warm start, and keep the candidate of lower J (off:
#: the shifted plan alone, as the examples were measured with).
WARM_FEEDBACK = False

#: Shrinking mode without hard constraints: a warm-started solve that ends
#: above the previous sample's J is solved again from the cold start
#: (section 2's initial controls, with the continuation of a cold solve)
#: and the lower J is kept.  Along the plan,
#: the remaining optimum can only fall from sample to sample (Bellman's
#: principle); a rise says the measured state moved the shifted plan into
#: another basin (on an unstable stretch the warm start's open-loop rollout
#: falls over: on the rover's 1 s lifted phase against a heavier arm a warm start
#: converged to a plan that spins the arm round, J 550, where the cold start
#: converged to J 29 upright).  In receding mode the horizon's end moves and
#: J may rise without that; with hard constraints a lower J is not a more
#: feasible plan.
COLD_RETRY = True


def restart(layout, *, x0: np.ndarray, t0: float, steps: list[int], durations: list[float]):
    """The same compiled layout started at ``x0``, ``t0`` with these steps and durations."""
    return layout.restart(x0=x0, t0=t0, steps=steps, durations=durations)


def suffix_problem(problem, j: int, x0: np.ndarray | None = None):
    """The problem from phase ``j`` on (names kept, no fixed horizon).

    ``x0`` (the user states), when given, replaces the file's initial state:
    every solve restarts from a measurement, so a suffix's own start state is
    only what building it checks its first phase's constraints against.
    """
    names = problem.phase_names
    # The suffix's first phase starts at the measured state: a reset there
    # has already happened on the plant (and would be bad input on a first phase).
    phases = [ph.model_copy(update={"name": names[i]} if i > j or
                            getattr(ph, "reset", None) is None else
                            {"name": names[i], "reset": None})
              for i, ph in enumerate(problem.phases) if i >= j]
    update = {"phases": phases, "horizon": None}
    if x0 is not None:
        update["initial"] = {name: float(v) for name, v in zip(problem.states, x0)}
    sub = problem.model_copy(update=update)
    sub.source = problem.source
    return sub


class Controller:
    """Plans from a measured state every sample (see the module's docstring).

    Parameters
    ----------
    prep : Prepared
        The compiled problem.
    problem : Problem
        With its ``[mpc]`` table (checked by :func:`~mpdopt_cli.spec.mpc.check_mpc`).
    sample_phases : list of int
        The phases the loop samples in: a prepared problem is built for each
        phase suffix here, before the loop.
    max_iter : int, optional
        Iterations per sample (default ``[mpc] max_iter``).
    """

    def __init__(self, prep, problem, sample_phases: list[int], *,
                 max_iter: int | None = None) -> None:
        self.problem = problem
        self.mpc = problem.mpc
        self.mode = self.mpc.mode
        self.max_iter = self.mpc.max_iter if max_iter is None else int(max_iter)
        self.method = prep.method
        #: Whether the problem has hard constraints (section 6): every sample's
        #: solve enforces them on its restarted grid (api.solve puts them there).
        self.hard = getattr(prep, "hard", None) is not None
        self.feedback = bool(self.mpc.feedback)
        #: Samples solved again from the cold start (:data:`COLD_RETRY`), and
        #: those whose cold plan was kept.
        self.cold_solves = self.cold_kept = 0
        self.last_cold = None
        if self.feedback and self.method != "ddp":
            raise ProblemError(f"feedback gains come from the ddp method, but this problem "
                               f"is solved by '{self.method}'", file=problem.source,
                               path="mpc.feedback", hint='set solver.method = "ddp"')
        self.steps = [ph.steps for ph in problem.phases]
        self.durations = [ph.duration for ph in problem.phases]
        self.starts = np.concatenate([[0.0], np.cumsum(self.durations)])
        self.smoothing = prep.smoothing
        self.backend = backend = prep.backend.name
        self.preps = {0: prep}
        #: Suffixes whose build refused the file's initial state at their
        #: first phase's start (a state bound or path constraint of a later
        #: phase that x0 violates at t = 0): the file passed its own checks,
        #: so the refusal is of a start state no solve uses; built by
        #: :meth:`prep_for` from the plant's state when the loop gets there.
        self.deferred: dict[int, ProblemError] = {}
        for j in sorted(set(sample_phases) - {0}):  # (receding: the plant's phases, when it
            try:                                    # switches)
                self.preps[j] = api.Prepared(suffix_problem(problem, j), backend)
            except ProblemError as exc:
                self.deferred[j] = exc
        self.compile_s = sum(p.compile_s for k, p in self.preps.items() if k)
        # The method's first-call work (ddp's stagewise kernels) on every base
        # layout now, so each restart shares it and the loop compiles nothing.
        self.compile_s += sum(p.warm(self.method) for p in self.preps.values())

    def prep_for(self, j: int, starts) -> "api.Prepared":
        """The prepared problem from phase ``j`` on.

        Parameters
        ----------
        j : int
        starts : iterable of ndarray or None
            Start states to build a deferred suffix from, tried in order (the
            plant's measured state, then the latest plan's state at the
            phase's start); the user states first, None skipped.  A suffix
            built up front ignores them.

        Raises
        ------
        PlanFailed
            No start state given passes the suffix's start checks.
        """
        if j in self.preps:
            return self.preps[j]
        n = len(self.problem.states)
        for x in starts:
            if x is None:
                continue
            try:
                prep = api.Prepared(suffix_problem(self.problem, j, np.asarray(x)[:n]),
                                    self.backend)
            except ProblemError:
                continue
            self.compile_s += prep.compile_s + prep.warm(self.method)
            self.preps[j] = prep
            del self.deferred[j]
            return prep
        name = self.problem.phase_names[j]
        raise PlanFailed(f"the problem from phase '{name}' on cannot start from the "
                         f"plant's state: {self.deferred[j]}")

    def horizon_of(self, t_s: float, phase: int, step: int) -> tuple[int, list[int], list[float]]:
        """(first phase, steps, durations) of the problem solved at ``t_s``."""
        if self.mode == "receding":
            return 0, list(self.steps), list(self.durations)
        h = self.durations[phase] / self.steps[phase]
        left = self.steps[phase] - step
        return (phase, [left] + self.steps[phase + 1:],
                [left * h] + self.durations[phase + 1:])

    def solve(self, y: np.ndarray, t_s: float, phase: int, step: int, warm: Plan | None,
              *, max_iter: int | None = None):
        """Solve from the measured model state ``y`` at ``t_s``.

        Parameters
        ----------
        y : ndarray, shape (n,)
            The measured state (the model's state).
        phase, step : int
            Where ``t_s`` lies on the problem's grid (shrinking mode).
        warm : Plan or None
            The previous plan shifted by Ts (None: the cold start of section 2).
        max_iter : int, optional
            Default: this controller's per-sample limit.

        Returns
        -------
        plan : Plan or None
            None when the solve failed.
        result : Result
        """
        first, steps, durations = self.horizon_of(t_s, phase, step)
        base = self.prep_for(first, [y, None if warm is None else warm.X[0]])
        layout = restart(base.layout, x0=np.asarray(y, float), t0=float(t_s), steps=steps,
                         durations=durations)
        prep = copy.copy(base)
        prep.layout = layout
        init = None
        #: Which warm start this sample's solve began from ("shifted", "feedback", None).
        self.last_warm = None
        if warm is not None:
            warm, self.last_warm = self.choose_warm(prep, y, t_s, first, steps,
                                                       durations, warm)
            init = layout.join(_split(warm.U, steps), np.asarray(durations, float))
            if self.hard and WARM_MULTIPLIERS and self.mode == "receding" \
                    and warm.constraint_state is not None and warm.result is not None:
                init = self._warm_result(warm, steps)
        # the file's method as `mpdopt solve` runs it ("auto" with its second path)
        budget = self.max_iter if max_iter is None else max_iter
        result = api.solve(prep, init=init, max_iter=budget)
        if result.cause == "interrupted":
            raise KeyboardInterrupt
        if failed(result):
            return None, result
        #: Whether this sample was solved again from the cold start, and kept it.
        self.last_cold = None
        if (COLD_RETRY and warm is not None and self.mode == "shrinking" and not self.hard
                and warm.result is not None and result.cost > warm.result.cost):
            cold = api.solve(prep, max_iter=budget)
            if cold.cause == "interrupted":
                raise KeyboardInterrupt
            self.last_cold = bool(not failed(cold) and cold.cost < result.cost)
            self.cold_solves += 1
            if self.last_cold:
                self.cold_kept += 1
                result = cold
        return self._plan(layout, result, durations, steps), result

    def choose_warm(self, prep, y: np.ndarray, t_s: float, first: int, steps: list[int],
                    durations: list[float], warm: Plan) -> tuple[Plan, str]:
        """The warm start of lower J: the shifted plan, or its feedback rollout.

        Parameters
        ----------
        prep : Prepared
            With the sample's restarted layout.
        y : ndarray, shape (n,)
            The measured model state.
        t_s : float
            The sample's time.
        first, steps, durations
            The sample's horizon (:meth:`horizon_of`).
        warm : Plan
            The previous plan shifted by Ts.

        Returns
        -------
        plan : Plan
            ``warm``, or a copy with the feedback rollout's controls.
        which : str
            "shifted" or "feedback".
        """
        layout = prep.layout
        if (not WARM_FEEDBACK or warm.gains is None or layout.node_controls
                or any(self._guarded(first + j) for j in range(len(steps)))):
            return warm, "shifted"
        T = np.asarray(durations, float)
        bounds = api.decision_bounds(prep)
        U_fb = self._feedback_rollout(prep, y, t_s, first, steps, durations, warm, bounds)
        if U_fb is None:
            return warm, "shifted"

        def cost(U):
            w = layout.join(_split(U, steps), T)
            if bounds is not None:
                w = np.clip(w, bounds[0], bounds[1])
            with np.errstate(all="ignore"):
                J = float(layout.cost(w))
            return J if np.isfinite(J) else np.inf

        J_open, J_fb = cost(warm.U), cost(U_fb)
        #: (J of the shifted plan, J of the feedback rollout) of the last choice.
        self.last_warm_costs = (J_open, J_fb)
        if not J_fb < J_open:
            return warm, "shifted"
        return Plan(U=U_fb, X=warm.X, h=warm.h, gains=warm.gains,
                    constraint_state=warm.constraint_state, result=warm.result), "feedback"

    def _guarded(self, i: int) -> bool:
        """Whether phase ``i`` of the problem ends at a guard's crossing."""
        return getattr(self.problem.phases[i], "guard", None) is not None

    def _feedback_rollout(self, prep, y, t_s, first, steps, durations, warm: Plan, bounds):
        """The controls of the shifted plan fed back on the model from ``y``, or None.

        The model's RK4 on the sample's grid (the layout's own integrator),
        with its parameters and the resets between phases: what the restarted
        layout evaluates for these controls, step by step.
        """
        phases = prep.compiled.phases
        p = np.asarray(prep.layout.p, float)
        n = len(y)
        need = sum(steps)
        U = _split(warm.U, steps)
        U = np.concatenate(U) if U else warm.U[:0]
        X = warm.X
        G = warm.gains
        lo = hi = None
        if bounds is not None and not self.smoothing:
            m = U.shape[1]
            lo, hi = bounds[0][:m], bounds[1][:m]  # (the bounds repeat every step)
        out = np.empty_like(U)
        x = np.array(y, float)
        t = float(t_s)
        k = 0
        with np.errstate(all="ignore"):
            for j, (N, T) in enumerate(zip(steps, durations)):
                ph = phases[j]  # (the suffix's own phases: its first is `first`)
                h = T / N
                if j > 0 and ph.reset is not None:
                    x = np.array(ph.reset(x[None], U[k:k + 1], p, np.array([t]))[0],
                                 float).reshape(-1)
                for i in range(N):
                    kk = min(k, len(G) - 1, len(X) - 1)
                    u = U[k] + G[kk][:, :n] @ (x - X[kk][:n])
                    if lo is not None:
                        u = np.minimum(np.maximum(u, lo), hi)
                    out[k] = u
                    x = _rk4(ph.rhs, x, u, p, t + i * h, h)
                    k += 1
                t += T
        if k != need or not (np.isfinite(out).all() and np.isfinite(x).all()):
            return None
        return out

    def _warm_result(self, warm: Plan, steps: list[int]):
        """The previous Result with the shifted plan's inputs and multipliers.

        ``api.solve`` reuses a previous solve's multipliers and penalties only
        through ``init=Result`` on the same grid (receding mode: the file's
        steps every sample); its controls are then read from the result's
        rows, so the rows get the shifted inputs (the last repeated at each
        phase's end node, as a result lays them out).
        """
        init = copy.copy(warm.result)
        rows = np.vstack([np.vstack([U, U[-1:]]) for U in _split(warm.U, steps)])
        if self.smoothing:
            init.v = rows
        else:
            init.u = rows
        init.constraint_state = warm.constraint_state
        return init

    def _plan(self, layout, result, durations, steps) -> Plan:
        U, _ = layout.split(result.w)
        states = result.x if not self.smoothing else np.hstack([result.x, result.u])
        rows, start = [], 0
        for N in steps:
            rows.append(states[start:start + N])
            start += N + 1
        X = np.vstack(rows + [states[-1:]])
        h = np.concatenate([np.full(N, T / N) for N, T in zip(steps, durations)])
        gains = getattr(result, "gains", None)
        G = np.concatenate([np.asarray(g, float) for g in gains]) if gains else None
        return Plan(U=np.concatenate(U), X=X, h=h, gains=G,
                    constraint_state=getattr(result, "constraint_state", None), result=result)


def failed(result) -> bool:
    """Whether a sample's solve failed (nothing usable to apply).

    A non-finite trajectory always is.  Without hard constraints, so is
    status 2 (the optimiser's failure), as before.  With them, status 2 also
    says that the outer loop stopped above ``constraint_tol`` (stalled,
    capped penalties): its last iterate is a finite plan closer to feasible
    than the shifted previous one, so it is applied and the sample counted
    as not converged.
    """
    if not np.isfinite(result.cost) or getattr(result, "failure", None) is not None:
        return True
    if result.status != 2:
        return False
    return getattr(result, "constraint_violation", None) is None


def _rk4(rhs, x: np.ndarray, u: np.ndarray, p: np.ndarray, t: float, h: float) -> np.ndarray:
    """One classical RK4 step of dx/dt = f(x, u, t) under the held input ``u``."""
    def f(xs, ts):
        return np.asarray(rhs(xs[None], u[None], p, np.array([ts]))[0][0], float)

    # RK4's coefficients from its tableau, in the arithmetic of the backends' step
    c, w, a = RK4.nodes, RK4.weights, RK4.coupling
    k = f(x, t)
    acc = w[0] * k
    for s in range(1, len(w)):
        k = f(x + a[s] * h * k, t + c[s] * h)
        acc = acc + w[s] * k
    return x + h / RK4.denominator * acc


def _split(U: np.ndarray, steps: list[int]) -> list[np.ndarray]:
    """Flat per-step inputs as one array per phase of ``steps`` (padded with the last)."""
    need = sum(steps)
    if len(U) < need:
        U = np.concatenate([U, np.repeat(U[-1:], need - len(U), axis=0)])
    out, start = [], 0
    for N in steps:
        out.append(U[start:start + N])
        start += N
    return out


class PlanFailed(SolverError):
    """The first plan could not be computed (nothing to fall back on)."""
