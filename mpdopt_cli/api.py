"""The Python API: everything the command line does is one call away.

>>> from mpdopt_cli import load_problem, solve, write_results
>>> problem = load_problem("problems/lq-double-integrator.toml")
>>> result = solve(problem, method="lbfgs")
>>> write_results(result, "results/lq")

:func:`solve` runs the pipeline of the method: validated problem → symbolic
model (smoothing applied) → compiled callables → backend (forward RK4 and its
discrete adjoint) → optimiser → :class:`~mpdopt_cli.result.Result`.
"""

from __future__ import annotations

import time
from functools import cached_property
from pathlib import Path
from typing import Any, Callable

import numpy as np

from . import constraints
from .backends import Layout, make_backend
from .errors import ProblemError
from .optimize import METHODS, minimize
from .optimize.base import one_scale
from .status import outcome as method_outcome
from .result import PhaseResult, Result
from .status import Status
from .spec import Problem, load_problem
from .symbolic import build_model, compile_model
from .symbolic.compile import CompiledModel
from .symbolic.structure import linear_quadratic

__all__ = ["load_problem", "prepare", "solve", "solve_many", "write_results", "read_results", "decision_bounds",
           "evaluate_controls", "Prepared"]


class Prepared:
    """A problem compiled and ready to solve (reusable across solves).

    Attributes
    ----------
    problem : Problem
    compiled : CompiledModel
    backend : Backend
    layout : Layout
    compile_s : float
        Seconds spent building the numeric model (including code generation
        or the cache load of the compiled backend).
    """

    def __init__(self, problem: Problem, backend: str | None = None, *,
                 repeated: bool = False, batch=None) -> None:
        start = time.perf_counter()
        self.problem = problem
        hard = constraints.has_hard_constraints(problem)
        # a hard point constraint's ½fᵀQf is not part of J (constraints.soft_problem)
        symbolic = build_model(constraints.soft_problem(problem) if hard else problem)
        self.compiled: CompiledModel = compile_model(symbolic)
        name = backend or problem.solver.backend
        if name == "auto" and not repeated:  # the tape for a model not compiled yet
            try:
                from .backends.tape_backend import auto_backend
            except ImportError:  # no numba: make_backend's own fallback
                pass
            else:
                name = auto_backend(self.compiled, problem.solver.method)
        self.backend = make_backend(name, self.compiled, batch=batch)
        sym = self.compiled.symbolic
        bounded = bool(np.isfinite(sym.control_lower).any() or np.isfinite(sym.control_upper).any())
        self.layout = Layout(self.backend, node_controls=sym.smoothing and bounded)
        #: The hard constraints (None without any); they set ``layout.node_terms``.
        self.hard: constraints.HardConstraints | None = (
            constraints.HardConstraints(problem, sym, self.layout) if hard else None)
        self._warmed: set[str] = set()
        #: Seconds of that spent on the first-call work of the file's method
        #: (:meth:`warm`; 0 when not done here).
        self.kernels_s = 0.0
        # With the compiled backend the method's kernels are compiled (or
        # loaded) here too, so compile time is counted (and shown) where it
        # happens and a solve's time is the optimisation alone; with the
        # numpy reference they are compiled by the first solve (see `solve`),
        # where they count as compile time as well.
        if self.backend.name in ("numba", "tape"):  # (the tape: its cached machine code)
            self.kernels_s = self.warm(self.method)
        if self.backend.name == "numba":
            from .backends.tape_backend import mark_ready
            mark_ready(self.compiled, problem.solver.method)  # auto may take them now
        self.compile_s = time.perf_counter() - start

    def warm(self, method: str) -> float:
        """Do what the first solve by ``method`` would otherwise do first.

        numba compiles a kernel, or loads its cached machine code, on the
        kernel's first call; the symbolic structure test of ddp's stages
        (:attr:`quadratic`) is a few sympy derivatives.  Done here once per
        method, on tiny inputs of the types a solve passes (one compiled
        signature each), so that they are counted as compile time.

        Parameters
        ----------
        method : str
            A resolved method (not "auto").

        Returns
        -------
        float
            Seconds spent; 0 when already done for this method.
        """
        if method in self._warmed:
            return 0.0
        start = time.perf_counter()
        self._warmed.add(method)
        cls = METHODS.get(method)
        # (an unknown method, or one that does not apply: the solve says why, at once)
        if cls is not None and cls.applicable(self.layout) is None:
            cls.warm(self.layout)
            if method == "ddp":
                self.quadratic  # noqa: B018  (decides ddp's default stages)
        return time.perf_counter() - start

    @property
    def method(self) -> str:
        """The file's method, "auto" resolved (see :meth:`resolve`)."""
        return self.resolve(self.problem.solver.method)

    def resolve(self, method: str) -> str:
        """``method``, or for "auto" "ddp" where it applies, else "lbfgs"."""
        if method == "auto":  # the measured winner wherever it applies (bench/results.md)
            return "ddp" if METHODS["ddp"].applicable(self.layout) is None else "lbfgs"
        return method

    @cached_property
    def quadratic(self) -> bool:
        """J is exactly quadratic in the decision vector (no bounds, see
        :func:`~mpdopt_cli.symbolic.structure.linear_quadratic`)."""
        return decision_bounds(self) is None and linear_quadratic(self.compiled.symbolic)

    @property
    def smoothing(self) -> bool:
        return self.compiled.symbolic.smoothing


def prepare(problem: Problem | str | Path, *, backend: str | None = None,
            repeated: bool = False, batch=None) -> Prepared:
    """Validate (if given a path) and compile a problem.

    ``repeated``: the model will be solved many times (a closed loop), so
    ``backend = "auto"`` compiles its kernels instead of starting on the
    tape (see :func:`~mpdopt_cli.backends.tape_backend.auto_backend`).
    ``batch``: a :class:`~mpdopt_cli.backends.lockstep.Session` whose
    lock-step group a numpy-backend solve joins (see :func:`solve_many`).
    """
    if not isinstance(problem, Problem):
        problem = load_problem(problem)
    return Prepared(problem, backend, repeated=repeated, batch=batch)


def solve(problem: Problem | str | Path | Prepared, *, method: str | None = None,
          line_search: str | None = None, max_iter: int | None = None,
          tol: float | None = None, gtol: float | None = None, memory: int | None = None,
          backend: str | None = None, init: Any = None,
          continuation: list[float] | None = None,
          callback: Callable[[Any], None] | None = None,
          timings: dict[str, float] | None = None) -> Result:
    """Solve a problem: minimise the discrete J of section 2 of the contract.

    Parameters
    ----------
    problem : Problem, path or Prepared
        A validated problem, a path to a problem file, or a prepared one.
    method, line_search, max_iter, tol, gtol, memory, backend
        Override the problem's ``[solver]`` table.
    init : Result, ndarray or None
        Warm start: a previous result (controls resampled onto this grid when
        the step counts differ) or a decision vector.
    continuation : list of float, optional
        Override ``[solver] continuation``: solve first with the point
        penalties scaled by these factors, each stage warm-starting the next.
    callback : callable, optional
        ``callback(intermediate_result)`` after every iteration; raise
        ``StopIteration`` to stop.
    timings : dict, optional
        Timings already spent (``load_s``), completed in the result.

    Returns
    -------
    Result
    """
    t_start = time.perf_counter()
    if isinstance(problem, Prepared):
        prep = problem
        compile_s = (timings or {}).get("compile_s", prep.compile_s)
    else:
        prep = prepare(problem, backend=backend)
        compile_s = prep.compile_s
    spec = prep.problem
    opts = spec.solver
    if prep.hard is not None:  # a restarted layout gets the constraints' terms on its grid
        prep.hard.on(prep.layout)
    requested = method or opts.method
    method = prep.resolve(method) if method else prep.method
    line_search = line_search or opts.line_search
    layout = prep.layout
    layout.nfev = 0
    w0 = _initial(prep, init)
    bounds = decision_bounds(prep)
    if bounds is not None:
        w0 = np.clip(w0, *bounds)

    compile_s += prep.warm(method)  # 0 when prepare() or an earlier solve did it
    start = None  # what replaced a guess whose rollout is not finite (see start.py)
    with prep.backend.member():  # a lock-step batch's member (backends/lockstep.py)
        solve_start = time.perf_counter()
        f0 = layout.cost(w0)
        if not np.isfinite(f0) and requested == "auto" and init is None:
            from .start import finite_start
            start = finite_start(prep, w0)
            if start is not None:
                w0 = start.w
                f0 = layout.cost(w0)
        outcome = None  # the constraints' outer loop, when there are hard constraints
        if not np.isfinite(f0):
            opt = None
            w = w0
            status, success, cause = Status.FAILED, False, "trajectory_not_finite"
            message = "the trajectory is not finite at the initial guess"
            history, nit, gnorm = [float("inf")], 0, float("nan")
        else:
            run = dict(method=method, line_search=line_search,
                       max_iter=opts.max_iter if max_iter is None else max_iter,
                       tol=opts.tol if tol is None else tol,
                       gtol=opts.gtol if gtol is None else gtol, stop=opts.stop,
                       memory=opts.memory if memory is None else memory,
                       bounds=bounds, fun_only=layout.cost,
                       hessp=layout.hessp if method == "newton-cg" else None)
            second = None
            if continuation is None:
                continuation = _stages(prep, method, init)
                second = _second_path(prep, method, requested, init, continuation)
            stages = list(continuation)  # max_iter bounds all stages together
            outcome = None
            opt, history, nit, others = None, [float(f0)], 0, []
            try:
                if prep.hard is not None:
                    if not prep.hard.soft_penalties:
                        stages = []  # no penalty left for a continuation to scale
                    outcome = _constrained(prep, w0, stages, run, callback, init)
                    opt, history, nit = outcome.opt, outcome.history, outcome.nit
                else:
                    opt, history, nit = _penalty_continuation(layout, w0, stages, run, callback)
                if second is not None and opt.status != 3:
                    paths = [list(stages), second]
                    opt, history, nit, stages, others = _better(layout, w0, run, callback,
                                                                (opt, history, nit), stages, second)
                    if others[0][0].status != 3 and _disagree(opt.fun, others[0][0].fun) \
                            and list(THIRD_PATH) not in paths:
                        # two paths, two basins: a third, gentler one (see THIRD_PATH)
                        paths.append(list(THIRD_PATH))
                        opt, history, nit, stages, more = _better(
                            layout, w0, run, callback, (opt, history, nit), stages,
                            list(THIRD_PATH), done=nit + sum(o[2] for o in others))
                        others += more
                    if opt.status == Status.MAX_ITER and list(LAST_PATH) not in paths \
                            and all(o[0].status != 3 for o in others):
                        # the least J is no minimum: the paths crawled (see LAST_PATH)
                        opt, history, nit, stages, more = _better(
                            layout, w0, run, callback, (opt, history, nit), stages,
                            list(LAST_PATH),
                            done=nit + sum(o[2] for o in others))
                        others += more
            except KeyboardInterrupt:
                # a stop between two optimiser runs (an evaluation of a path's
                # start, or between its stages; a lock-step batch's stop lands
                # at any member's next sweep): the best path so far, stopped
                if prep.hard is not None:
                    raise
                opt = _stopped(opt, w0, f0)
            w = opt.x
            status, success, message = Status(opt.status), bool(opt.success), str(opt.message)
            cause = opt.cause
            if stages:
                message += " (after penalty continuation over " + ", ".join(
                    f"{f:g}" for f in stages) + ")"
            if others:
                message += ("; the other continuation path" + ("s" if len(others) > 1 else "")
                            + " ended at " + ", ".join(f"J = {o[0].fun:.9g} in {o[2]} iterations"
                                                       for o in others))
            if start is not None:
                message += f"; {start.note}"
            gnorm = float(opt.gradient_norm)
        solve_s = time.perf_counter() - solve_start

        hook, layout.node_terms = layout.node_terms, None  # J of section 2, as reported
        try:
            try:
                ev = layout.evaluate(w, gradient=True)
            except KeyboardInterrupt:  # a stop at this last sweep: the results, stopped
                ev = layout.evaluate(w, gradient=True)
                status, success, message = method_outcome("interrupted")
                cause = "interrupted"
        finally:
            layout.node_terms = hook
        failure = ev.failure
        if failure is not None:
            status, success, cause = Status.FAILED, False, "trajectory_not_finite"
            message = (f"the trajectory is not finite from t = {failure['time']:.6g} s "
                       f"in phase '{failure['phase']}'; " + message)
    result = _result(prep, w, ev, layout)
    if prep.hard is not None:
        status, success, message, cause = _constraint_results(
            prep, result, w, outcome, failure, status, success, message, cause)
    result.success, result.status, result.message = success, Status(status), message
    result.cause = cause
    result.nit, result.nfev = nit, layout.nfev
    result.cost_history = history
    result.start = None if start is None else {"rule": start.rule, "note": start.note,
                                                "nit": int(start.nit)}
    if opt is not None:
        result.gradient_norm = gnorm
        result.projected_gradient_norm = gnorm
    # ddp's step search is its own rollout, not the file's line search
    result.method = method
    result.gains = None if opt is None else opt.get("gains")
    result.line_search = "rollout" if method == "ddp" else line_search
    result.failure = failure
    result.timings = {"load_s": 0.0, **(timings or {}), "compile_s": compile_s,
                      "solve_s": solve_s}
    result.wall_time_s = (time.perf_counter() - t_start) + result.timings["load_s"]
    return result


def solve_many(problems: list[Problem | str | Path], *, inits: list[Any] | None = None,
               backend: str | None = None, width: int = 64, **options) -> list[Result]:
    """Solve several problems, each exactly as :func:`solve` would alone.

    With the numpy reference backend the solves run in lock-step threads:
    those that share a model (a parameter sweep, the starts of a
    multi-start) evaluate their sweeps together, one batched sweep per round
    (:mod:`~mpdopt_cli.backends.lockstep`), which costs about one solve's
    sweep.  With the compiled backend they run one after the other: its
    sweep has no per-call overhead to share (``make bench``, table 6).

    Parameters
    ----------
    problems : list of Problem or path
    inits : list, optional
        One warm start per problem (see :func:`solve`), e.g. the starts of a
        multi-start of one problem.
    backend : str, optional
        Overrides every problem's ``solver.backend``.
    width : int
        Most solves running at once.
    **options
        Passed to every :func:`solve`.

    Returns
    -------
    list of Result
        In the order of ``problems``.
    """
    inits = [None] * len(problems) if inits is None else list(inits)
    if len(inits) != len(problems):
        raise ProblemError(f"{len(inits)} initial guesses for {len(problems)} problems",
                           path="inits")
    problems = [p if isinstance(p, Problem) else load_problem(p) for p in problems]
    names = [backend or p.solver.backend for p in problems]
    if not any(name == "numpy" for name in names):
        return [solve(p, backend=backend, init=i, **options) for p, i in zip(problems, inits)]
    from concurrent.futures import ThreadPoolExecutor

    from .backends import lockstep
    with lockstep.session() as session:
        preps = [prepare(p, backend=backend, batch=session) for p in problems]
        with ThreadPoolExecutor(max_workers=max(1, min(width, len(preps)))) as pool:
            futures = [pool.submit(solve, prep, init=i, **options)
                       for prep, i in zip(preps, inits)]
            try:
                return [f.result() for f in futures]
            except KeyboardInterrupt:
                session.stop()  # every solve ends at its next sweep, interrupted
                return [f.result() for f in futures]


def _stages(prep: Prepared, method: str, init: Any) -> list[float]:
    """The penalty-continuation factors of a solve.

    No stages on a warm start (already near the solution as written), and
    none by default for the Newton method on an exactly quadratic J (one step
    reaches the minimum at any weight, so stages would only repeat it);
    otherwise the file's.
    """
    opts = prep.problem.solver
    if init is not None:
        return []
    if method == "ddp" and "continuation" not in opts.model_fields_set and prep.quadratic:
        return []
    return list(opts.continuation)


#: The default method's second continuation path (see :func:`_second_path`).
SECOND_PATH = [1e-2, 1e-1]
#: A second path's J must be below the first's by this (relative) to be taken.
BETTER = 1e-9


def _second_path(prep: Prepared, method: str, requested: str, init: Any,
                 stages: list[float]) -> list[float] | None:
    """The default method's second continuation path, or None for none.

    Penalty continuation picks a basin: on a problem with several local
    minima (the rover with other parameters or weights, measured by
    ``bench/robustness.py``) the weak first stage of one schedule can settle
    on a motion that the stagewise Newton steps, with their feedback
    rollouts, never leave, while another schedule reaches a much lower J.
    So ``method = "auto"`` runs ddp along a second schedule from the same
    start and keeps the lower J: stages at 1e-2 and 1e-1, a first stage
    strong enough to keep the constraints' pull (or none, where that is the
    first schedule).  A ddp solve costs a few tens of iterations, far
    less than the L-BFGS solve a switch of method would cost.  Not on a
    warm start, a given ``continuation``, an exactly quadratic J (one
    minimum, reached by one Newton step), or hard constraints (the outer
    loop's multipliers belong to the path it followed).
    """
    if requested != "auto" or method != "ddp" or init is not None or prep.quadratic \
            or prep.hard is not None:
        return None
    second = list(SECOND_PATH) if list(stages) != SECOND_PATH else []
    return second


#: The default method's third path, run where the first two end in different
#: minima (:func:`_disagree`): a first stage at 1e-5, far weaker than the
#: others', then a decade of penalty per two stages.  Measured on the rover
#: with its lift-off time optimised and other parameters (bench/robustness.py):
#: where the two paths end 2.6x and 4.9x above the least J found, this one
#: reaches it.
THIRD_PATH = [1e-5, 1e-3, 1e-1]
#: Two paths "disagree" when their J differ by more than this (relative).
DISAGREE = 1e-6

#: The default method's last path, the problem as written (no continuation),
#: run where the path of the least J ends at the iteration limit.  A weak first stage
#: can leave the iterate where the Hessian of J is strongly indefinite all
#: the way (every ddp step shifted by δ ~ 1e2-1e3, a gradient-like crawl):
#: measured on a rover variant of bench/robustness.py (variant 8 of
#: rover-upright), all three paths end at the limit of 10000 iterations (J
#: 470.39, 676.39, 6575.27; L-BFGS 503.55), while the problem as written
#: converges, at J 388.67 in 6779 iterations.  Run only then, so that no
#: converged solve pays for it.
LAST_PATH: list[float] = []


def _disagree(a: float, b: float) -> bool:
    """Two J that are not one minimum: apart by more than :data:`DISAGREE`."""
    return bool(np.isfinite(a) and np.isfinite(b)
                and abs(a - b) > DISAGREE * max(abs(a), abs(b), 1.0))


def _stopped(opt, w0: np.ndarray, f0: float):
    """The optimiser result kept so far (or the start, before any), as an interrupted one."""
    from .optimize.base import OptimizeResult

    status, success, message = method_outcome("interrupted")
    out = OptimizeResult(opt) if opt is not None else OptimizeResult(
        x=w0, fun=float(f0), nit=0, gradient_norm=float("nan"))
    out.update(status=status, success=success, message=message, cause="interrupted")
    return out


def _better(layout: Layout, w0: np.ndarray, run: dict, callback, best, stages, path,
            done: int | None = None):
    """Run continuation ``path`` from ``w0``; keep it where its J is lower.

    Returns
    -------
    opt, history, nit, stages
        The path kept (``best`` unless ``path`` ends lower) and its stages.
    others : list
        The ``(opt, history, nit)`` of the path not kept.
    """
    other = _penalty_continuation(layout, w0, path, run,
                                  _offset(callback, best[2] if done is None else done))
    if other[0].status != 3 and other[0].fun < best[0].fun - \
            BETTER * max(abs(best[0].fun), 1.0):
        return (*other, path, [best])
    return (*best, stages, [other])


def _offset(callback, nit: int):
    """``callback`` with the iterations of an earlier path added to ``nit``."""
    if callback is None:
        return None

    def shifted(state):
        state["nit"] = nit + state.nit
        callback(state)
    return shifted


def _penalty_continuation(layout: Layout, w: np.ndarray, stages: list[float], run: dict, callback):
    """Penalty continuation: the scaled stages, then the solve as written.

    Returns
    -------
    opt : OptimizeResult
        The last stage run (the final one unless a stage was stopped).
    history : list of float
        The TRUE J (the problem as written) at the start and after every
        iteration of every stage.
    nit : int
        Iterations of all stages.
    """
    true_p = layout.p.copy()

    def true_cost(x: np.ndarray) -> float:
        scaled, layout.p = layout.p, true_p
        try:
            return layout.cost(x)
        finally:
            layout.p = scaled

    history = [true_cost(w)]
    if not stages:
        return _final(layout, w, stages, run, callback, history, 0)
    # One stop scale for all stages (base.one_scale): a stage's own start, at
    # a raised penalty, has a gradient far larger than the first stage's
    # (the final stage of rover-upright-liftoff: 2.5e5, where its first
    # stage starts at 7e3), and its test, relative to that, stopped it short
    # of the optimum.
    with one_scale():
        return _staged(layout, w, stages, run, callback, history, true_p, true_cost)


def _staged(layout, w, stages, run, callback, history, true_p, true_cost):
    """The stages of :func:`_penalty_continuation`, then the solve as written."""
    nit = 0
    try:
        for k, factor in enumerate(stages):
            layout.set_penalty_scale(factor)

            def stage_callback(state, _k=k, _done=nit):
                state["fun"] = true_cost(state.x)
                state["stage"] = f"{_k + 1}/{len(stages) + 1}"
                state["nit"] = _done + state.nit  # counted over all stages
                history.append(state["fun"])
                if callback is not None:
                    callback(state)

            opt = _minimize(layout, w, stage_callback,
                            {**run, "max_iter": run["max_iter"] - nit})
            nit += int(opt.nit)
            w = opt.x
            if opt.status == 3:  # stopped by the callback or interrupted
                return opt, history, nit
    finally:
        layout.p = true_p
    return _final(layout, w, stages, run, callback, history, nit)


def _final(layout, w, stages, run, callback, history, nit):
    """The last run of :func:`_penalty_continuation`: the problem as written, from ``w``."""
    def final_callback(state):
        if stages:
            state["stage"] = f"{len(stages) + 1}/{len(stages) + 1}"
            state["nit"] = nit + state.nit
        if callback is not None:
            callback(state)

    opt = _minimize(layout, w, final_callback,
                    {**run, "max_iter": max(run["max_iter"] - nit, 0)})
    history += [float(c) for c in opt.cost_history[1:]]
    if opt.cause == "max_iter" and nit:  # the limit is on all stages together
        opt.message = method_outcome("max_iter", max_iter=int(run["max_iter"]))[2]
    return opt, history, nit + int(opt.nit)


def _constrained(prep: Prepared, w0: np.ndarray, stages: list[float], run: dict, callback,
                 init: Any):
    """The augmented-Lagrangian outer loop around :func:`_penalty_continuation` (first outer
    iteration: with the penalty continuation of any soft point constraints)."""
    from .constraints import augmented

    def inner(w, options, each, first):
        opt, _, nit = _penalty_continuation(prep.layout, w, stages if first else [], options, each)
        return opt, nit

    previous = init.constraint_state if isinstance(init, Result) else None
    hard = prep.hard.on(prep.layout)
    return augmented.solve(prep.layout, hard.nodes, w0, run, inner,
                           tol=hard.tol, previous=previous, callback=callback)


def _constraint_results(prep: Prepared, result: Result, w: np.ndarray, outcome, failure,
                        status: Status, success: bool, message: str,
                        cause: str | None) -> tuple[Status, bool, str, str | None]:
    """Fill the constraint fields of ``result``; the solve's status, success, message, cause.

    Converged needs the optimiser's own test and every violation within
    ``constraint_tol``; otherwise the message names the worst constraint.
    """
    from .constraints import augmented, outcome_message, report, state_bounds
    hard = prep.hard.on(prep.layout)
    final = augmented.measure(prep.layout, hard.nodes, w)
    state = outcome.state if outcome is not None else hard.state
    entries = report(hard, final, state)
    result.constraints = entries
    result.constraint_violation = float(max((e["max_violation"] for e in entries),
                                            default=0.0))
    result.constraint_state_bounds = state_bounds(prep.problem)
    result.constraint_state = state
    if outcome is None:  # no solve ran (not finite at the start)
        result.penalty_capped, result.outer_iterations = False, 0
        return status, success, message, cause
    result.penalty_capped = bool(outcome.capped)
    result.outer_iterations = int(outcome.outer)
    if failure is not None:
        return status, False, message, cause
    message = outcome_message(outcome, entries, hard.tol, message)
    if outcome.converged and success:
        return Status.CONVERGED, True, message, cause
    if outcome.reason == "stopped":
        return status, False, message, cause
    return (Status.MAX_ITER if outcome.reason == "iterations" else Status.FAILED), False, \
        message, f"constraints_{outcome.reason}"


#: The keys of a solve's ``run`` that every method's loop takes
#: (:func:`~mpdopt_cli.optimize.minimize`); the others are arguments of some methods.
_LOOP = ("method", "max_iter", "tol", "gtol", "bounds", "stop")


def _minimize(layout: Layout, w: np.ndarray, callback, run: dict):
    """One optimiser run of ``run["method"]`` (a key of :data:`~mpdopt_cli.optimize.METHODS`).

    ``run`` holds the arguments of every method (the file's ``line_search``
    and ``memory`` always have a value): each method gets those it declares.
    """
    own = METHODS[run["method"]].arguments
    extra = set(run) - set(_LOOP) - {k for cls in METHODS.values() for k in cls.arguments}
    if extra:  # a key no method takes is a mistake of the caller, not an option to drop
        raise ValueError(f"no optimiser takes {sorted(extra)}")
    return minimize(layout, w, callback=callback, **{k: run[k] for k in _LOOP},
                    **{k: v for k, v in run.items() if k in own})


def _initial(prep: Prepared, init: Any) -> np.ndarray:
    layout = prep.layout
    if init is None:
        return layout.initial()
    if isinstance(init, np.ndarray):
        if init.shape != (layout.size,):
            raise ProblemError(f"initial guess has shape {init.shape}, expected "
                               f"({layout.size},)", path="init")
        return init.astype(float)
    if isinstance(init, Result):
        return warm_start(prep, init)
    raise ProblemError("init must be a Result or an array", path="init")


def warm_start(prep: Prepared, previous: Result) -> np.ndarray:
    """The decision vector of a previous result, resampled onto this grid.

    The inputs (controls, or their rates with smoothing) of each phase are
    taken from the previous result's rows and interpolated, piecewise
    constant, at this problem's step midpoints.
    """
    layout = prep.layout
    model = prep.compiled
    names = model.symbolic.control_names
    prev_inputs = previous.v if prep.smoothing else previous.u
    if prev_inputs is None or list(previous.control_names) != list(names):
        raise ProblemError("the warm-start results have other controls "
                           f"({previous.control_names}) than this problem ({names})",
                           path="init")
    controls = []
    durations = layout.durations0.copy()
    for i, ph in enumerate(model.phases):
        rows = previous.phase_index == i
        if not rows.any():
            raise ProblemError(f"the warm-start results have no phase {i + 1}", path="init")
        t_prev = previous.t[rows][:-1]
        vals = prev_inputs[rows][:-1]
        t0 = t_prev[0] if len(t_prev) else 0.0
        span = previous.phases[i].t_end - previous.phases[i].t_start
        s_prev = (t_prev - t0) / span if span > 0 else np.zeros(len(t_prev))
        s_new = (np.arange(layout.steps[i]) + 0.5) / layout.steps[i]
        idx = np.clip(np.searchsorted(s_prev, s_new, side="right") - 1, 0, len(vals) - 1)
        controls.append(vals[idx])
        if ph.optimize_duration:
            durations[i] = span
    return layout.join(controls, durations)


def decision_bounds(prep: Prepared):
    """Box bounds of w: on the controls, or on their node values with smoothing."""
    sym = prep.compiled.symbolic
    if sym.smoothing and not prep.layout.node_controls:
        return prep.layout.bounds(None, None)
    return prep.layout.bounds(sym.control_lower, sym.control_upper)


def _result(prep: Prepared, w: np.ndarray, ev, layout: Layout) -> Result:
    """Lay the trajectory out as section 3 of the contract says."""
    sym = prep.compiled.symbolic
    n_user = len(sym.state_names)
    m_user = len(sym.control_names)
    U, T = layout.split(w)
    times = layout.backend.node_times(T)
    t_rows, idx_rows, x_rows, u_rows, v_rows, phases = [], [], [], [], [], []
    for i, (ph, X, tt) in enumerate(zip(prep.compiled.phases, ev.states, times)):
        Ui = U[i]
        t_rows.append(tt)
        idx_rows.append(np.full(len(tt), i))
        x_rows.append(X[:, :n_user])
        if sym.smoothing:
            u_rows.append(X[:, n_user:n_user + m_user])
            v_rows.append(np.vstack([Ui, Ui[-1:]]))
        else:
            u_rows.append(np.vstack([Ui, Ui[-1:]]) if m_user else np.zeros((len(tt), 0)))
        res = ev.residuals[i]
        phases.append(PhaseResult(
            name=ph.name, t_start=float(tt[0]), t_end=float(tt[-1]), steps=int(layout.steps[i]),
            running_cost=float(ev.running[i]), point_cost=float(ev.point[i]),
            residual=float(np.linalg.norm(res)) if len(res) else None))
    u_all = np.vstack(u_rows)
    lower, upper = sym.control_lower, sym.control_upper
    active = {}
    for j, c in enumerate(sym.control_names):
        if np.isfinite(lower[j]) or np.isfinite(upper[j]):
            col = np.concatenate([r[:-1, j] for r in u_rows])
            scale = 1e-9 * max(1.0, np.max(np.abs(col)) if len(col) else 1.0)
            hit = (np.abs(col - lower[j]) <= scale) | (np.abs(col - upper[j]) <= scale)
            active[c] = float(np.mean(hit)) if len(col) else 0.0
    grad = layout.gradient_vector(ev, w) if ev.grad_u is not None else np.zeros_like(w)
    return Result(
        problem=sym.name, success=False, status=Status.FAILED, message="", nit=0, nfev=0,
        cost=float(ev.cost), cost_history=[], gradient_norm=float(np.max(np.abs(grad)))
        if grad.size else 0.0,
        state_names=list(sym.state_names), control_names=list(sym.control_names),
        phases=phases, t=np.concatenate(t_rows), phase_index=np.concatenate(idx_rows),
        x=np.vstack(x_rows), u=u_all, v=np.vstack(v_rows) if sym.smoothing else None,
        w=np.array(w, float), smoothing=sym.smoothing, backend=layout.backend.name,
        parameters=dict(sym.parameters), durations=[float(d) for d in T],
        active_bound_fraction=active, source=sym.source, problem_spec=prep.problem)


def evaluate_controls(problem: Problem | Prepared, controls: list[np.ndarray],
                      durations: np.ndarray | None = None):
    """Integrate given inputs (section 2) and return the backend's Evaluation."""
    prep = problem if isinstance(problem, Prepared) else Prepared(problem)
    layout = prep.layout
    w = layout.join(controls, durations)
    return layout.evaluate(w, gradient=False)


def write_results(result: Result, folder: str | Path, **kwargs) -> Path:
    """Write the results folder of section 3 (see :mod:`mpdopt_cli.report`)."""
    from .report import write_results as _write
    return _write(result, folder, **kwargs)


def read_results(folder: str | Path) -> Result:
    """Read a results folder back into a :class:`Result`."""
    from .report import read_results as _read
    return _read(folder)
