"""The augmented-Lagrangian outer loop (Powell-Hestenes-Rockafellar) around any method.

Each outer iteration minimises J + Σ_c Σ_k ψ_c(g_c,k) (:func:`~.nodes.phr`)
with the file's method, from the last iterate, to an inner tolerance that
tightens from :data:`INNER_START` to the file's ``gtol`` by
:data:`INNER_FACTOR` per iteration.  Then, as GRAMPC and ALTRO do:

* the multipliers take their first-order update λ ← ρ (y + λ/ρ − Π(y + λ/ρ))
  only when the inner solve met its tolerance (a multiplier estimated at a
  point that is not a minimiser of the subproblem is no estimate);
* the penalty of each constraint whose largest violation did not fall to
  :data:`PROGRESS` of its previous value is raised by :data:`PENALTY_FACTOR`,
  up to :data:`PENALTY_CAP` times its start, where it stays (reported, never
  hidden: an infeasible problem ends there);
* every constraint is divided by its own scale (its finite bounds and its
  size along the initial trajectory), so the penalties of a constraint
  measured in millimetres and one in kilometres act alike, and the penalty
  starts at :data:`PENALTY_START` times max(1, |J|) at the start (a hard
  point constraint starts at its Q instead).

It stops converged when the inner solve met the file's own test and the
largest violation is at most ``constraint_tol``.  Where GRAMPC leaves the
outer iteration count to the user, here the inner iteration budget
(``max_iter``) is shared by all outer iterations, so a solve never runs
longer than the file says.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..status import outcome
from .nodes import Multipliers, NodeConstraints, make_hook, phr

#: Starting penalty of a constraint, in J per scaled unit squared, per max(1, |J_0|).
PENALTY_START = 10.0
#: Factor on a penalty whose violation did not fall enough.
PENALTY_FACTOR = 10.0
#: Largest penalty, as a multiple of the starting one.
PENALTY_CAP = 1e8
#: A violation must fall below this fraction of its previous value.
PROGRESS = 0.1
#: Inner tolerance (on the projected gradient, as ``gtol``) of the first outer iteration.
INNER_START = 1e-3
#: Factor on the inner tolerance per outer iteration (down to the file's gtol).
INNER_FACTOR = 1e-2
#: Most outer iterations.
MAX_OUTER = 60
#: Infeasibility: after this many penalty raises in a row the largest scaled
#: violation must have fallen below STALL_FALL of its value before them (a
#: feasible problem's falls about as fast as 1/penalty), else the loop stops.
STALL_RAISES = 4
STALL_FALL = 0.5


@dataclass
class Measure:
    """Constraint values at one decision vector.

    Attributes
    ----------
    cost : float
        J of section 2 (without the augmented terms).
    g : list of ndarray
        g of every constraint at its nodes.
    times : list of ndarray
        The node times of every constraint's nodes, seconds.
    violation : ndarray, shape (C,)
        Largest violation of every constraint over its counted nodes.
    evaluation : Evaluation
        The sweep without the augmented terms.
    """

    cost: float
    g: list[np.ndarray]
    times: list[np.ndarray]
    violation: np.ndarray
    evaluation: object


def measure(layout, nodes: NodeConstraints, w: np.ndarray) -> Measure:
    """J and every g at w (one forward sweep without the augmented terms)."""
    hook, layout.node_terms = layout.node_terms, None
    try:
        ev = layout.evaluate(w, gradient=False)
    finally:
        layout.node_terms = hook
    U, T = layout.split(w)
    times = layout.backend.node_times(T)
    with np.errstate(all="ignore"):
        g = nodes.values(ev.states, U, times, layout.p)
    t = [times[c.phase][nodes.nodes(k)] for k, c in enumerate(nodes.constraints)]
    viol = np.zeros(len(nodes))
    for k, c in enumerate(nodes.constraints):
        v = c.violation(g[k])[nodes.counted(k)]
        viol[k] = np.max(v, initial=0.0) if np.isfinite(v).all() else np.inf
    return Measure(float(ev.cost), g, t, viol, ev)


def initial_state(nodes: NodeConstraints, start: Measure, tol: float,
                  previous: Multipliers | None = None) -> Multipliers:
    """Scales, starting penalties and zero multipliers, or a fitting warm start's.

    The scale of a constraint is the largest of its finite bounds' sizes and
    of |g| along the start; one at the level of ``tol`` says nothing of the
    constraint's units (g = 0 at a start that meets it), and 1 is taken.
    """
    names = _names(nodes)
    if fits(previous, nodes):
        # the same constraint set: its multipliers and penalties go on where they ended
        return previous.copy()
    C = len(nodes)
    scale = np.ones(C)
    for k, c in enumerate(nodes.constraints):
        finite = [abs(b) for b in (c.lower, c.upper) if np.isfinite(b)]
        g = np.real(start.g[k])
        size = np.max(np.abs(g[np.isfinite(g)]), initial=0.0)
        s = max(finite + [size])
        scale[k] = s if np.isfinite(s) and s > 100.0 * tol else 1.0
    J = abs(start.cost) if np.isfinite(start.cost) else 1.0
    penalty = np.full(C, PENALTY_START * max(1.0, J))
    for k, c in enumerate(nodes.constraints):
        if c.penalty is not None:  # a hard point's Q, per unit of g squared
            penalty[k] = c.penalty * scale[k] ** 2
    return Multipliers(scale=scale, penalty=penalty, start=penalty.copy(),
                       lam=[np.zeros(len(nodes.nodes(k))) for k in range(C)], names=names)


def _names(nodes: NodeConstraints) -> list[str]:
    return [f"{c.phase_name}/{c.name}" for c in nodes.constraints]


def fits(previous: Multipliers | None, nodes: NodeConstraints) -> bool:
    """Whether a warm start's state belongs to this constraint set (names and nodes)."""
    return (previous is not None and previous.names == _names(nodes)
            and [len(x) for x in previous.lam] == [len(nodes.nodes(k)) for k in range(len(nodes))])


@dataclass
class Outcome:
    """What the outer loop ends with."""

    opt: object
    history: list[float]
    nit: int
    state: Multipliers
    outer: int
    capped: bool
    final: Measure
    converged: bool
    reason: str


def solve(layout, nodes: NodeConstraints, w0: np.ndarray, run: dict, inner, *,
          tol: float, previous: Multipliers | None = None, callback=None) -> Outcome:
    """Minimise J subject to the constraints of ``nodes`` with the method of ``run``.

    Parameters
    ----------
    layout : Layout
        Its ``node_terms`` is set to the augmented terms for the solve (and
        restored after).
    nodes : NodeConstraints
    w0 : ndarray
        Start (inside the box bounds).
    run : dict
        The options of one optimiser run (``max_iter`` is the budget of all
        outer iterations together, ``gtol`` the final inner tolerance).
    inner : callable
        ``inner(w, run, callback, first) -> (opt, nit)``: one inner solve
        (``first``: the first outer iteration, which may run the penalty
        continuation of the soft point constraints).
    tol : float
        ``constraint_tol``: the largest violation accepted.
    previous : Multipliers, optional
        A warm start's state (used when it fits this constraint set).
    callback : callable, optional
        Called after every inner iteration, with ``fun`` the TRUE J and
        ``violation`` the largest violation at the iterate.

    Returns
    -------
    Outcome
    """
    start = measure(layout, nodes, w0)
    state = initial_state(nodes, start, tol, previous)
    warm = fits(previous, nodes)
    saved = layout.node_terms
    layout.node_terms = make_hook(nodes, state)
    history = [start.cost]
    nit, outer, capped = 0, 0, False
    last = start.violation.copy()
    gtol_final = float(run["gtol"])
    # from a warm start's multipliers the subproblem is the final one already
    omega = gtol_final if warm else max(gtol_final, INNER_START)
    w = w0
    opt, final, converged, reason = None, start, False, "iterations"
    raised, trail = 0, [float(np.max(start.violation / state.scale, initial=0.0))]

    def each(res):
        m = measure(layout, nodes, res.x)
        res["fun"] = m.cost
        res["violation"] = float(np.max(m.violation, initial=0.0))
        res["nit"] = nit + res.nit
        res["stage"] = f"AL {outer}"
        history.append(m.cost)
        if callback is not None:
            callback(res)

    try:
        while True:
            outer += 1
            budget = int(run["max_iter"]) - nit
            opt, used = inner(w, {**run, "gtol": omega, "max_iter": max(budget, 0)}, each,
                              outer == 1)
            nit += int(used)
            if opt.cause == "max_iter" and nit > used:  # the limit is on all outer iterations
                opt.message = outcome("max_iter", max_iter=int(run["max_iter"]))[2]
            w = opt.x
            final = measure(layout, nodes, w)
            worst = float(np.max(final.violation, initial=0.0))
            met = bool(opt.success)
            if opt.status == 3 or not np.isfinite(worst):
                reason = "stopped"
                break
            if met:  # the first-order multiplier update (only at a subproblem's minimiser)
                for k, c in enumerate(nodes.constraints):
                    counted = nodes.counted(k)
                    _, _, update = phr(np.real(final.g[k]), state.lam[k], state.penalty[k],
                                       state.scale[k], c.lower, c.upper)
                    state.lam[k] = np.where(counted, update, 0.0)
            if met and omega <= gtol_final and worst <= tol:
                converged, reason = True, "converged"
                break
            if opt.status == 1 or nit >= int(run["max_iter"]):
                reason = "iterations"
                break
            if not met and not used:  # a failure that did not move: nothing left to try
                reason = "inner"
                break
            # Penalties rise where the scaled violation did not fall below PROGRESS
            # times the largest scaled violation of the previous iterate: a
            # constraint already far below the others is left alone (its
            # penalty would only make the subproblem stiff), one that lags is
            # pushed (ALGENCAN's rule, per constraint).
            scaled = final.violation / state.scale
            level = PROGRESS * float(np.max(last / state.scale, initial=0.0))
            bumped, falling = False, False
            for k in range(len(nodes)):
                v = final.violation[k]
                if v > tol and scaled[k] > level:
                    cap = PENALTY_CAP * state.start[k]
                    if state.penalty[k] < cap:
                        state.penalty[k] = min(state.penalty[k] * PENALTY_FACTOR, cap)
                        bumped = True
                    else:
                        capped = True
                elif v > tol:
                    falling = True
            last = final.violation
            if worst > tol and not (bumped or falling) and omega <= gtol_final:
                reason = "capped"
                break
            raised = raised + 1 if bumped else 0
            trail.append(float(np.max(scaled, initial=0.0)))
            if worst > tol and raised >= STALL_RAISES and \
                    trail[-1] > STALL_FALL * trail[-1 - STALL_RAISES]:
                reason = "stalled"
                break
            if outer >= MAX_OUTER:
                reason = "outer"
                break
            # feasible already: only the multipliers and the final tolerance are left
            omega = gtol_final if worst <= tol else max(gtol_final, omega * INNER_FACTOR)
    finally:
        layout.node_terms = saved
    capped = capped or bool(np.any(state.penalty >= PENALTY_CAP * state.start * (1 - 1e-12)))
    return Outcome(opt=opt, history=history, nit=nit, state=state, outer=outer, capped=capped,
                   final=final, converged=converged, reason=reason)
