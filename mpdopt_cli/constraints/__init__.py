"""Hard constraints (docs/format.md §6): state bounds, path constraints and
exact point constraints, enforced by an augmented Lagrangian around every method.

:class:`HardConstraints` is what a prepared problem holds: the constraints
lowered to sympy (:mod:`.spec`), their node evaluation with exact Jacobians
and the ``Layout.node_terms`` hook (:mod:`.nodes`); :mod:`.augmented` runs
the outer loop; :func:`report` lays the outcome out for the results.
"""

from __future__ import annotations

import numpy as np
import sympy as sp

from ..errors import ProblemError
from .augmented import PENALTY_CAP, PENALTY_FACTOR, STALL_RAISES, Measure, Outcome, initial_state, measure
from .nodes import Multipliers, NodeConstraints, make_hook
from .spec import Constraint, has_hard_constraints, lower_constraints, soft_problem

__all__ = ["Constraint", "HardConstraints", "Multipliers", "has_hard_constraints",
           "report", "soft_problem", "worst_message"]


class HardConstraints:
    """The hard constraints of a prepared problem.

    Building it lowers the constraints, generates their node functions,
    refuses a constraint that the initial state violates where no decision
    can change it, and sets ``layout.node_terms`` to the augmented terms at
    their starting multipliers and penalties (so that every method, and
    anything that asks the layout for J, sees the augmented J).

    Parameters
    ----------
    problem : Problem
        The validated problem (as written).
    model : SymbolicModel
        Its symbolic model (built from :func:`soft_problem`).
    layout : Layout

    Raises
    ------
    ProblemError
        A bad constraint expression or bound, or a constraint violated at
        t = 0 that no decision can change.
    """

    def __init__(self, problem, model, layout) -> None:
        self.problem = problem
        self.tol = float(problem.solver.constraint_tol)
        self.constraints = lower_constraints(problem, model)
        self.nodes = NodeConstraints(self.constraints, model, list(layout.steps))
        symbols = set(model.x) | set(model.u) | {model.t}
        p_values = dict(zip(model.p, layout.p))
        for c in self.constraints:
            if c.expr.free_symbols & symbols:
                continue
            # g is a constant: no decision changes it anywhere
            value = complex(sp.N(c.expr.xreplace(p_values), 17))
            g = value.real if value.imag == 0 else float("nan")
            v = float(c.violation(np.array([g]))[0]) if np.isfinite(g) else np.inf
            if not v <= self.tol:
                raise ProblemError(
                    f"the constraint '{c.name}' is the constant {g:.6g}, outside its bounds "
                    f"[{c.lower:g}, {c.upper:g}], and no decision can change it",
                    file=problem.source, path=c.path)
        t0, x0 = float(layout.backend.t0), layout.backend.x0  # (Backend declares both)
        for c, g in self.nodes.start_violations(x0, layout.p, t0):
            v = float(c.violation(np.array([g]))[0])
            if not v <= self.tol:
                raise ProblemError(
                    f"the constraint '{c.name}' is violated at t = {t0:g} by the initial "
                    f"state (g = {g:.6g}, bounds [{c.lower:g}, {c.upper:g}], violation "
                    f"{v:.3g} > constraint_tol {self.tol:g}), and no decision can change it",
                    file=problem.source, path=c.path,
                    hint="change the initial state or the bound")
        self.layout, self.base = layout, None
        self.start = measure(layout, self.nodes, layout.initial())
        self.state = initial_state(self.nodes, self.start, self.tol)
        layout.node_terms = make_hook(self.nodes, self.state)

    def on(self, layout) -> "HardConstraints":
        """These constraints on ``layout``: this object, or for a layout from
        ``Layout.restart`` (other step counts, start state or time) a copy whose
        node functions (the same generated code) and hook fit its grid.

        A restarted start state is a measurement, not a file's bad input: it
        is not checked (the first node of a constraint that no decision can
        change is left out of the terms anyway).
        """
        if layout is self.layout:
            return self
        if getattr(layout, "_hard", None) is not None and layout._hard.base is self:
            return layout._hard
        copy = object.__new__(HardConstraints)
        copy.__dict__.update(self.__dict__)
        copy.base, copy.layout = self, layout
        copy.nodes = self.nodes.on_steps(list(layout.steps))
        copy.start = measure(layout, copy.nodes, layout.initial())
        copy.state = initial_state(copy.nodes, copy.start, self.tol)
        layout.node_terms = make_hook(copy.nodes, copy.state)
        layout._hard = copy
        return copy

    @property
    def soft_penalties(self) -> bool:
        """Whether some point constraint is still a penalty (continuation applies)."""
        return any(p.point_constraint is not None and not p.point_constraint.hard
                   for p in self.problem.phases)


def report(hard: HardConstraints, final: Measure, state: Multipliers) -> list[dict]:
    """One dict per constraint, as ``Result.constraints`` holds them.

    Keys: name, kind, phase (its name), max_violation, t_max_violation,
    active_nodes, multiplier_max (the summary's), and t, g, lower, upper,
    multiplier (J per unit of g, per node) and state (figures and tables).
    """
    tol = hard.tol
    out = []
    multipliers = state.multipliers()
    for k, c in enumerate(hard.constraints):
        g = np.real(np.asarray(final.g[k], float))
        t = np.asarray(final.times[k], float)
        viol = c.violation(g)
        bounds = [b for b in (c.lower, c.upper) if np.isfinite(b)]
        distance = np.min(np.abs(g[:, None] - np.array(bounds)[None, :]), axis=1)
        if c.equality:
            active = len(g)
        else:
            active = int(np.sum(distance <= tol))
        worst = float(np.max(viol, initial=0.0))
        at = int(np.argmax(viol)) if worst > 0 else int(np.argmin(distance))
        lam = np.asarray(multipliers[k], float)
        out.append({
            "name": c.name, "kind": c.kind, "phase": c.phase_name,
            "max_violation": worst, "t_max_violation": float(t[at]),
            "active_nodes": int(active),
            "multiplier_max": float(np.max(np.abs(lam), initial=0.0)),
            "t": t, "g": g, "lower": float(c.lower), "upper": float(c.upper),
            "multiplier": lam, "state": c.state,
        })
    return out


def worst_message(entries: list[dict], tol: float) -> str:
    """'the constraint X of phase P is violated by V at t = T s' for the worst entry."""
    worst = max(entries, key=lambda e: e["max_violation"])
    return (f"the constraint '{worst['name']}' of phase '{worst['phase']}' is violated by "
            f"{worst['max_violation']:.3g} at t = {worst['t_max_violation']:.6g} s "
            f"(constraint_tol = {tol:g})")


def state_bounds(problem) -> dict[str, tuple[float, float]]:
    """State name -> (lower, upper) for the states the file bounds."""
    return {name: (float(lo), float(hi)) for name, (lo, hi) in problem.state_bounds.items()}


def outcome_message(outcome: Outcome, entries: list[dict], tol: float, base: str) -> str:
    """The solve's message: the optimiser's, then what the constraints ended with."""
    worst = max((e["max_violation"] for e in entries), default=0.0)
    tail = f"{outcome.outer} augmented-Lagrangian iteration{'s' if outcome.outer != 1 else ''}"
    if outcome.converged:
        return (f"{base}; hard constraints hold: largest violation {worst:.2g} <= "
                f"constraint_tol {tol:g} after {tail}")
    text = worst_message(entries, tol) + f" after {tail}"
    if outcome.opt is not None and not outcome.opt.success:
        text = f"{base}; {text}"
    if outcome.reason == "stalled":
        text += ("; the largest violation stopped falling while the penalties rose "
                 f"{PENALTY_FACTOR ** STALL_RAISES:g}-fold, so the constraints may be "
                 "infeasible together")
    elif outcome.capped:
        text += (f"; a penalty reached its cap ({PENALTY_CAP:g} x its start), so the "
                 "constraints may be infeasible together")
    elif outcome.reason == "iterations":
        text += "; raise `solver.max_iter`"
    return text

