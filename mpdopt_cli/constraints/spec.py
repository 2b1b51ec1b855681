"""The hard constraints of a problem file, lowered to sympy (docs/format.md §6).

Every constraint is a scalar g(x, u, p, t) of the MODEL's symbols with the
bounds ``lower <= g <= upper`` (equal bounds: an equality) on a set of nodes
of one phase:

* a state bound ``[state_bounds] x = [lo, hi]`` gives one constraint per
  phase, g = x, at every node, named ``state_bounds.x``;
* a path constraint gives g = its ``expr`` at every node of its phase;
* a hard point constraint gives one equality f_j = 0 per entry of f, at the
  phase's last node only, named ``<phase>.point<j>``;
* a guard g (section 7) gives the equality g = 0 at the phase's last node
  (kind "guard", ``<phase>.guard``) and g >= 0 at its nodes k >= 1 (kind
  "path", ``<phase>.guard_nonneg``): the phase ends where g first reaches 0.

Expressions go through the whitelisted parser
(:func:`~mpdopt_cli.symbolic.parse.parse_expression`), never ``sympify``.
With smoothing the controls are states of the model (the same sympy
symbols), so a constraint on a control is one on the control state at the
node, as docs/format.md §6 says.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import sympy as sp

from ..errors import ProblemError
from ..spec.matrices import as_matrix
from ..symbolic.model import T_SYMBOL, SymbolicModel
from ..symbolic.parse import parse_expression

#: Kinds of constraint, as ``summary.json`` names them.
KINDS = ("path", "state_bound", "point", "guard")


@dataclass
class Constraint:
    """One scalar hard constraint ``lower <= g <= upper`` on nodes of one phase.

    Attributes
    ----------
    name : str
        Its name in reports (unique per phase).
    kind : {"path", "state_bound", "point", "guard"}
    phase : int
        Index of its phase.
    phase_name : str
    expr : sympy.Expr
        g in the model's symbols (states, inputs, parameters, t).
    lower, upper : float
        Bounds, ±inf for none; equal for an equality.
    path : str
        Key path in the problem file (named in errors).
    last_only : bool
        Only at the phase's last node (a point constraint), else at every node.
    penalty : float or None
        Starting penalty weight in units of J per unit g squared (a hard
        point constraint's Q_jj), or None for the default.
    state : str or None
        The bounded state's name (kind "state_bound").
    first_node : int
        The first node it holds at when not ``last_only`` (1 for a guard's
        g >= 0: the phase's start is the previous switch, not a crossing).
    """

    name: str
    kind: str
    phase: int
    phase_name: str
    expr: sp.Expr
    lower: float
    upper: float
    path: str
    last_only: bool = False
    penalty: float | None = None
    state: str | None = None
    first_node: int = 0

    @property
    def equality(self) -> bool:
        return self.lower == self.upper

    def violation(self, g: np.ndarray) -> np.ndarray:
        """How far each g lies outside [lower, upper] (0 inside), in g's units."""
        g = np.real(np.asarray(g, float))
        with np.errstate(invalid="ignore"):
            return np.maximum(np.maximum(g - self.upper, self.lower - g), 0.0)


def has_hard_constraints(problem: Any) -> bool:
    """True when the problem declares any hard constraint."""
    if any(lo > -math.inf or hi < math.inf for lo, hi in problem.state_bounds.values()):
        return True
    for phase in problem.phases:
        if phase.path_constraints:
            return True
        if phase.point_constraint is not None and phase.point_constraint.hard:
            return True
        if getattr(phase, "guard", None) is not None:
            return True
    return False


def soft_problem(problem: Any) -> Any:
    """The problem whose section-2 J the solver minimises beside the constraints.

    A hard point constraint's ½fᵀQf is not part of J (its Q is the starting
    penalty weight instead): the copy has Q = 0 there, so the model still
    reports the residual f but adds nothing to Φ.  Problems without a hard
    point constraint are returned as they are.
    """
    if not any(p.point_constraint is not None and p.point_constraint.hard
               for p in problem.phases):
        return problem
    copy = problem.model_copy(deep=True)
    for phase in copy.phases:
        pc = phase.point_constraint
        if pc is not None and pc.hard:
            pc.Q = 0.0
    copy.source = problem.source
    copy.overrides = list(problem.overrides)
    return copy


def lower_constraints(problem: Any, model: SymbolicModel) -> list[Constraint]:
    """Every hard constraint of ``problem`` in the symbols of ``model``.

    Parameters
    ----------
    problem : mpdopt_cli.spec.Problem
        The validated problem.
    model : SymbolicModel
        Its symbolic model (the names of states, controls and parameters).

    Returns
    -------
    list of Constraint
        In phase order; in each phase the state bounds (in state order), the
        path constraints, then the point constraint's entries.

    Raises
    ------
    ProblemError
        An expression that does not parse or names something unknown, a
        bound that is not a number or an expression of parameters, or bounds
        that leave no feasible value.
    """
    file = problem.source
    params = {name: sp.Symbol(name, real=True) for name in problem.parameters}
    values = {name: sp.Float(model.parameters[name]) for name in problem.parameters}
    names: dict[str, sp.Expr] = {s: sp.Symbol(s, real=True)
                                 for s in [*problem.states, *problem.controls]}
    names.update(params)
    names["t"] = T_SYMBOL
    out: list[Constraint] = []
    for i, (phase, pname) in enumerate(zip(problem.phases, problem.phase_names)):
        for state in problem.states:
            if state not in problem.state_bounds:
                continue
            lo, hi = (float(b) for b in problem.state_bounds[state])
            if lo == -math.inf and hi == math.inf:
                continue
            out.append(Constraint(
                name=f"state_bounds.{state}", kind="state_bound", phase=i, phase_name=pname,
                expr=names[state], lower=lo, upper=hi, path=f"state_bounds.{state}",
                state=state))
        for j, pc in enumerate(phase.path_constraints):
            at = f"phases[{i}].path_constraints[{j}]"
            expr = parse_expression(pc.expr, names, file=file, path=f"{at}.expr")
            lo = _bound(pc.lower, -math.inf, values, file, f"{at}.lower")
            hi = _bound(pc.upper, math.inf, values, file, f"{at}.upper")
            if not lo <= hi:
                raise ProblemError(f"need lower <= upper, got [{lo!r}, {hi!r}]", file=file,
                                   path=f"{at}.lower")
            if lo == -math.inf and hi == math.inf:
                continue
            out.append(Constraint(
                name=pc.name if pc.name is not None else f"{pname}.path{j + 1}", kind="path",
                phase=i, phase_name=pname, expr=expr, lower=lo, upper=hi, path=at))
        pc = phase.point_constraint
        if pc is not None and pc.hard:
            at = f"phases[{i}].point_constraint"
            Q = as_matrix(pc.Q, len(pc.f), path=f"{at}.Q", file=file)
            for j, source in enumerate(pc.f):
                expr = parse_expression(source, names, file=file, path=f"{at}.f[{j}]")
                q = float(Q[j, j])
                out.append(Constraint(
                    name=f"{pname}.point{j + 1}", kind="point", phase=i, phase_name=pname,
                    expr=expr, lower=0.0, upper=0.0, path=f"{at}.f[{j}]", last_only=True,
                    penalty=q if q > 0 else None))
        if getattr(phase, "guard", None) is not None:
            at = f"phases[{i}].guard"
            expr = parse_expression(phase.guard, names, file=file, path=at)
            out.append(Constraint(
                name=f"{pname}.guard", kind="guard", phase=i, phase_name=pname, expr=expr,
                lower=0.0, upper=0.0, path=at, last_only=True))
            out.append(Constraint(
                name=f"{pname}.guard_nonneg", kind="path", phase=i, phase_name=pname,
                expr=expr, lower=0.0, upper=math.inf, path=at, first_node=1))
    return out


def _bound(value: Any, default: float, values: dict[str, sp.Expr], file: str | None,
           path: str) -> float:
    """A bound: ``default`` when absent, a number, or an expression of parameters."""
    if value is None:
        return default
    if isinstance(value, float) and math.isinf(value):
        return value
    expr = parse_expression(value, values, file=file, path=path)
    number = complex(sp.N(expr, 17))
    if number.imag != 0.0 or not math.isfinite(number.real):
        raise ProblemError(f"does not evaluate to a finite real number (got {number})",
                           file=file, path=path)
    return float(number.real)
