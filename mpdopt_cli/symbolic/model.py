"""The symbolic model: a validated problem lowered to sympy, phase by phase.

:func:`build_model` parses every expression of a :class:`~mpdopt_cli.spec.Problem`
through the whitelisted parser and assembles, for each phase i,

* the explicit right-hand side f_i(x, u, p, t) (for the descriptor form
  E_i(x) dx/dt = N_i the model keeps E_i and N_i; see
  :mod:`mpdopt_cli.symbolic.compile` for how f_i = E_i⁻¹ N_i is formed),
* the running cost L_i = ½ xᵀQx x + ½ uᵀQu u + running,
* the point cost Φ_i = ½ fᵀQ f + terminal at the phase's end.

Control smoothing (docs/format.md §2; the MPDopt paper's eqs. 26-31)
is applied here, so nothing downstream knows about it: the state becomes
x̄ = [x; u], the decision variable is the rate v = du/dt, dx̄/dt = [f(x, u, t); v]
and L̄ = L + ½ vᵀQv v.  A point constraint then sees u as a state.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import sympy as sp

from ..errors import ProblemError
from ..spec.matrices import as_matrix
from .parse import parse_expression

#: The symbol of time since the start of the horizon.
T_SYMBOL = sp.Symbol("t", real=True)

#: A run-time factor on every point-constraint penalty (penalty continuation);
#: its name is not an identifier, so no problem file can refer to it.
PENALTY_SCALE = sp.Symbol("penalty scale", real=True)


@dataclass
class SymbolicPhase:
    """One phase of the symbolic model (state and control vectors of the model).

    Attributes
    ----------
    rhs : sympy.Matrix, shape (n, 1)
        f_i, explicit form; for the descriptor form E⁻¹N is formed on demand.
    mass : sympy.Matrix, shape (n, n) or None
        E_i(x) for the descriptor form, else None.
    running : sympy.Expr
        L_i(x, u, p, t).
    point : sympy.Expr
        Φ_i(x, u, p, t) evaluated at the phase's last node.
    residual : list of sympy.Expr
        The point constraint's f entries (for reporting |f|), possibly empty.
    reset : sympy.Matrix, shape (n, 1), or None
        R_i(x⁻, p, t): the phase's start state from the previous phase's end
        state x⁻ at the switch time t (the identity on every state the file
        does not name, the control states with smoothing included), or None
        for a continuous start.
    guard : sympy.Expr or None
        g(x, p, t) whose zero ends the phase (a constraint of the
        constraints layer, not part of J), or None.
    """

    name: str
    duration: float
    steps: int
    rhs: sp.Matrix
    mass: sp.Matrix | None
    running: sp.Expr
    point: sp.Expr
    residual: list[sp.Expr]
    optimize_duration: bool = False
    duration_bounds: tuple[float, float] | None = None
    reset: sp.Matrix | None = None
    guard: sp.Expr | None = None


@dataclass
class SymbolicModel:
    """A problem in sympy, with smoothing already applied.

    Attributes
    ----------
    x : list of sympy.Symbol
        The model's state vector (the user's states, then the smoothed
        controls when smoothing is on).
    u : list of sympy.Symbol
        The model's decision inputs: the user's controls, or their rates.
    p : list of sympy.Symbol
        Parameters, passed at run time as the vector ``p_values``; the last
        is :data:`PENALTY_SCALE` (1 for the problem as written).
    x0 : ndarray, shape (n,)
        Initial state of the model.
    """

    name: str
    x: list[sp.Symbol]
    u: list[sp.Symbol]
    p: list[sp.Symbol]
    p_values: np.ndarray
    x0: np.ndarray
    phases: list[SymbolicPhase]
    state_names: list[str]
    control_names: list[str]
    smoothing: bool
    control_lower: np.ndarray
    control_upper: np.ndarray
    horizon: float | None = None
    time_weight: float = 0.0
    source: str | None = None
    parameters: dict[str, float] = field(default_factory=dict)
    t: sp.Symbol = T_SYMBOL

    @property
    def n(self) -> int:
        return len(self.x)

    @property
    def m(self) -> int:
        return len(self.u)


def _quadratic(vec: list[sp.Expr], Q: np.ndarray) -> sp.Expr:
    """½ vᵀ Q v with only the nonzero entries of Q (keeps expressions small)."""
    total = sp.Integer(0)
    n = len(vec)
    for i in range(n):
        for j in range(n):
            q = float(Q[i, j])
            if q != 0.0:
                total += sp.Float(q) * vec[i] * vec[j] / 2
    return total


def _numeric(expr: sp.Expr, *, file: str | None, path: str) -> float:
    """Evaluate a constant expression (parameters, initial values) to a float."""
    value = complex(sp.N(expr, 17))
    if value.imag != 0.0 or not np.isfinite(value.real):
        raise ProblemError(f"does not evaluate to a finite real number (got {value})",
                           file=file, path=path)
    return float(value.real)


def _parameters(problem: Any, file: str | None) -> tuple[list[sp.Symbol], dict[str, float]]:
    """Parameters in file order; each may use the earlier ones."""
    symbols: list[sp.Symbol] = []
    values: dict[str, float] = {}
    known: dict[str, sp.Expr] = {}
    for name, source in problem.parameters.items():
        path = f"parameters.{name}"
        expr = parse_expression(source, known, file=file, path=path)
        values[name] = _numeric(expr, file=file, path=path)
        known[name] = sp.Float(values[name])
        symbols.append(sp.Symbol(name, real=True))
    return symbols, values


def build_model(problem: Any) -> SymbolicModel:
    """Lower a validated problem to sympy.

    Parameters
    ----------
    problem : mpdopt_cli.spec.Problem
        A validated problem.

    Returns
    -------
    SymbolicModel

    Raises
    ------
    ProblemError
        For an expression that does not parse or names something unknown, or
        a mass matrix that is singular whatever the state; a value set by
        ``--set KEY=VALUE`` is named as that option, not as the file.
    """
    try:
        return _build_model(problem)
    except ProblemError as exc:
        overrides = getattr(problem, "overrides", ())
        if not overrides:
            raise
        from ..spec.load import attribute_override
        raise attribute_override(exc, overrides) from None


def _check_mass(mass: sp.Matrix, known: dict[sp.Symbol, float], *, file: str | None,
                path: str) -> None:
    """Refuse a mass matrix E that is singular as written, before anything is compiled.

    A zero row or column is read off the expressions.  Otherwise E is
    evaluated (parameters at their values, every other name at three fixed
    pseudo-random points in [0.2, 0.8]); singular at each point it could be
    evaluated at means singular for every state (a constant E, or rows that
    are multiples of each other), which would divide by zero at the first
    step.  A matrix singular only somewhere remains the solver's concern.
    """
    n = mass.shape[0]
    for r in range(n):
        if all(e == 0 for e in mass.row(r)):
            raise ProblemError(f"row {r} of the mass matrix is zero, so E is singular for "
                               "every state", file=file, path=f"{path}[{r}]")
    for c in range(n):
        if all(e == 0 for e in mass.col(c)):
            raise ProblemError(f"column {c} of the mass matrix is zero, so E is singular "
                               "for every state", file=file, path=path)
    names = sorted(set().union(*(e.free_symbols for e in mass)) - set(known), key=str)
    rng = np.random.default_rng(0)
    tried, worst = 0, 0.0
    for _ in range(3):
        point = {**{s: sp.Float(v) for s, v in known.items()},
                 **{s: sp.Float(rng.uniform(0.2, 0.8)) for s in names}}
        try:
            values = np.array([[complex(e.xreplace(point).evalf(15)) for e in mass.row(r)]
                               for r in range(n)])
        except (TypeError, ValueError, ZeroDivisionError, OverflowError):
            continue
        if not np.isfinite(values).all() or np.abs(values.imag).max() > 0:
            continue
        sv = np.linalg.svd(values.real, compute_uv=False)
        ratio = float(sv[-1] / sv[0]) if sv[0] > 0 else 0.0
        tried, worst = tried + 1, max(worst, ratio)
        if ratio > 1e-12:
            return
    if tried:
        where = "" if not names else f" at every state tried ({tried} points)"
        raise ProblemError(f"the mass matrix is singular{where}: its smallest singular "
                           f"value is {worst:.1e} times its largest; E must be invertible",
                           file=file, path=path)


def _no_controls(expr: sp.Expr, controls: list[sp.Symbol], *, file: str | None, path: str,
                 what: str) -> None:
    """Refuse a guard or reset that names a control (section 7: states, parameters, t)."""
    named = sorted((s.name for s in expr.free_symbols & set(controls)))
    if named:
        raise ProblemError(f"{what} is an expression of states, parameters and t, not of "
                           f"controls; it names the control{'s' if len(named) > 1 else ''} "
                           f"{', '.join(repr(c) for c in named)}", file=file, path=path)


def _build_model(problem: Any) -> SymbolicModel:
    file = getattr(problem, "source", None)
    p_syms, p_values = _parameters(problem, file)
    const_names: dict[str, sp.Expr] = {s.name: sp.Float(p_values[s.name]) for s in p_syms}

    xs = [sp.Symbol(s, real=True) for s in problem.states]
    us = [sp.Symbol(c, real=True) for c in problem.controls]
    n, m = len(xs), len(us)
    names: dict[str, sp.Expr] = {s.name: s for s in xs + us + p_syms}
    names["t"] = T_SYMBOL

    x0 = [_numeric(parse_expression(problem.initial[s], const_names, file=file,
                                    path=f"initial.{s}"), file=file, path=f"initial.{s}")
          for s in problem.states]

    smoothing = bool(problem.smoothing is not None and problem.smoothing.enabled)
    if smoothing:
        sm = problem.smoothing
        vs = [sp.Symbol(f"{c}_rate", real=True) for c in problem.controls]
        Qv = as_matrix(sm.Qv, m, path="smoothing.Qv", file=file, definite=True)
        u_init = []
        for c in problem.controls:
            src = sm.initial.get(c, 0)
            path = f"smoothing.initial.{c}"
            u_init.append(_numeric(parse_expression(src, const_names, file=file, path=path),
                                   file=file, path=path))
        model_x, model_u = xs + us, vs
        x0 = x0 + u_init
    else:
        vs, Qv = [], None
        model_x, model_u = xs, us

    phases = []
    for i, (ph, pname) in enumerate(zip(problem.phases, problem.phase_names)):
        base = f"phases[{i}]"

        def parse(src: Any, path: str) -> sp.Expr:
            return parse_expression(src, names, file=file, path=path)

        mass = None
        if ph.dynamics is not None:
            f = [parse(ph.dynamics[s], f"{base}.dynamics.{s}") for s in problem.states]
        else:
            d = ph.descriptor
            f = [parse(e, f"{base}.descriptor.rhs[{j}]") for j, e in enumerate(d.rhs)]
            mass = sp.Matrix(n, n, lambda r, c: parse(
                d.mass_matrix[r][c], f"{base}.descriptor.mass_matrix[{r}][{c}]"))
            _check_mass(mass, {s: p_values[s.name] for s in p_syms}, file=file,
                        path=f"{base}.descriptor.mass_matrix")
            if smoothing:
                # E acts on the user's states only; the control states have
                # identity mass (du/dt = v).
                mass = sp.diag(mass, sp.eye(m))
        cost = ph.cost
        Qx = as_matrix(cost.Qx, n, path=f"{base}.cost.Qx", file=file)
        Qu = as_matrix(cost.Qu, m, path=f"{base}.cost.Qu", file=file)
        running = (_quadratic(xs, Qx) + _quadratic(us, Qu)
                   + parse(cost.running, f"{base}.cost.running"))
        if smoothing:
            running += _quadratic(vs, Qv)
            f = f + list(vs)
        point = parse(cost.terminal, f"{base}.cost.terminal")
        residual: list[sp.Expr] = []
        pc = ph.point_constraint
        if pc is not None:
            residual = [parse(e, f"{base}.point_constraint.f[{j}]") for j, e in enumerate(pc.f)]
            Q = as_matrix(pc.Q, len(residual), path=f"{base}.point_constraint.Q", file=file)
            point += PENALTY_SCALE * _quadratic(residual, Q)
        guard = None
        if getattr(ph, "guard", None) is not None:
            guard = parse(ph.guard, f"{base}.guard")
            _no_controls(guard, us, file=file, path=f"{base}.guard", what="a guard")
        reset = None
        if getattr(ph, "reset", None) is not None:
            # Identity on every state not named (the control states with
            # smoothing among them): those are continuous across the switch.
            entries = list(model_x)
            for j, s_name in enumerate(problem.states):
                if s_name in ph.reset:
                    path = f"{base}.reset.{s_name}"
                    entries[j] = parse(ph.reset[s_name], path)
                    _no_controls(entries[j], us, file=file, path=path, what="a reset")
            reset = sp.Matrix(entries)
        phases.append(SymbolicPhase(
            name=pname, duration=float(ph.duration), steps=int(ph.steps),
            rhs=sp.Matrix(f), mass=mass, running=running, point=point, residual=residual,
            optimize_duration=bool(ph.optimize_duration),
            duration_bounds=tuple(ph.duration_bounds) if ph.duration_bounds else None,
            reset=reset, guard=guard))

    lower = np.full(m, -np.inf)
    upper = np.full(m, np.inf)
    for j, c in enumerate(problem.controls):
        if c in problem.bounds:
            lower[j], upper[j] = problem.bounds[c]

    return SymbolicModel(
        name=problem.name, x=model_x, u=model_u, p=p_syms + [PENALTY_SCALE],
        p_values=np.array([p_values[s.name] for s in p_syms] + [1.0], dtype=float),
        x0=np.array(x0, dtype=float), phases=phases,
        state_names=list(problem.states), control_names=list(problem.controls),
        smoothing=smoothing, control_lower=lower, control_upper=upper,
        horizon=problem.horizon, time_weight=float(problem.time_weight),
        source=file, parameters=p_values)
