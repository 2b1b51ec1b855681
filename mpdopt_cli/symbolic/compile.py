"""From the symbolic model to numeric callables and their exact derivatives.

For each phase the compiler forms, symbolically,

* ``rhs(x, u, p, t) -> (f, L)``: f_i (n,) and the running cost L_i ();
* ``jac(x, u, p, t) -> (f_x, f_u, f_t, L_x, L_u, L_t)``: (n, n), (n, m), (n,),
  (n,), (m,), ();
* ``point(x, u, p, t) -> (Phi, res)``: Φ_i () and the point-constraint
  residual f_Ti (r,);
* ``point_grad(x, u, p, t) -> (Phi_x, Phi_u, Phi_t)``,

every one with a leading batch axis (the numpy dialect of
:mod:`~mpdopt_cli.symbolic.codegen`).  The numba dialect of the same
functions is kept as source for the compiled backend.

Descriptor form.  f_i = E_i(x)⁻¹ N_i(x, u, t) is formed by a symbolic LU solve
(``Matrix.LUsolve``, no simplification) and then differentiated exactly, so
the Jacobian is that of E⁻¹N itself.  Solving E numerically at each stage
instead needs ∂f/∂x = E⁻¹(∂N/∂x − Σ_j ∂E/∂x_j f_j) per stage; on the rover
(a 4×4 E(x) whose only state dependence is cos θ) the symbolic solve measured
faster, with common subexpressions shared (see ``bench/``).
"""

from __future__ import annotations

from pathlib import Path

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import sympy as sp

from ..cache import read_json, write_json
from ..errors import ProblemError
from .codegen import NUMPY_PRELUDE, Output, as_expr, compile_source, generate, source_hash
from .model import SymbolicModel, SymbolicPhase
from .parse import tree_size

#: Largest estimated size of the derivatives of one phase, in expression
#: nodes (:func:`compile_cost`).  The examples reach 1.0e5 (the rover's 4 x 4
#: descriptor, 2 s to differentiate); 1.5e6 (a dense 3 x 3 E(q) of a 3-link
#: pendulum, or a product of 30 sines) took one to several minutes.
MAX_COMPILE_COST = 500_000


@dataclass
class CompiledPhase:
    """Numeric callables of one phase (numpy dialect, batch axis first)."""

    name: str
    steps: int
    duration: float
    optimize_duration: bool
    duration_bounds: tuple[float, float] | None
    rhs: Callable
    jac: Callable
    point: Callable
    point_grad: Callable
    n_residual: int
    #: ``reset(x, u, p, t) -> (R, R_x, R_t)`` of a phase that starts with a
    #: reset (x the previous phase's end state, t the switch time; u unused),
    #: or None for a continuous start.
    reset: Callable | None = None


@dataclass
class CompiledModel:
    """The numeric model: what a backend integrates and differentiates.

    Attributes
    ----------
    phases : list of CompiledPhase
    x0 : ndarray, shape (n,)
    p : ndarray, shape (n_p,)
        Parameter values, passed to every callable.
    sources : dict of str to str
        Generated source per dialect (``"numpy"``, ``"numba"``), used by the
        compiled backend.  A phase whose expressions are those of an earlier
        phase j has no body of its own: its functions are that phase's
        (``rhs_3 = rhs_0``), so they are generated and compiled once.
    key : str
        :func:`model_key`: the hash that names the cached generated source.
    bodies : list of int
        For each phase, the first phase with the same expressions
        (:func:`phase_bodies`); backends may share their kernels likewise.
    """

    symbolic: SymbolicModel
    phases: list[CompiledPhase]
    x0: np.ndarray
    p: np.ndarray
    sources: dict[str, str]
    key: str
    bodies: list[int] = field(default_factory=list)

    @property
    def n(self) -> int:
        return self.symbolic.n

    @property
    def m(self) -> int:
        return self.symbolic.m


def explicit_rhs(phase: SymbolicPhase) -> sp.Matrix:
    """f_i: the phase's right-hand side, E⁻¹N for the descriptor form."""
    if phase.mass is None:
        return phase.rhs
    return phase.mass.LUsolve(phase.rhs)


def phase_outputs(model: SymbolicModel, phase: SymbolicPhase) -> dict[str, list[Output]]:
    """The outputs of the four functions of one phase (symbolic).

    Every phase has the same signature: with no controls the u-derivatives
    are zero-width, and with no point constraint ``res`` has length 0.
    """
    X, U, t = sp.Matrix(model.x), sp.Matrix(model.u), model.t
    n, m = len(model.x), len(model.u)
    f = explicit_rhs(phase)
    L = as_expr(phase.running)
    Phi = as_expr(phase.point)

    def grad(e: sp.Expr, v: list[sp.Symbol]) -> sp.Matrix:
        if not v:
            return sp.zeros(0, 1)
        return sp.Matrix([sp.diff(e, s) for s in v])

    f_u = f.jacobian(U) if m else sp.zeros(n, 0)
    res = sp.Matrix(phase.residual) if phase.residual else sp.zeros(0, 1)
    return {
        "rhs": [Output("f", f), Output("L", L)],
        "jac": [Output("f_x", f.jacobian(X), matrix=True), Output("f_u", f_u, matrix=True),
                Output("f_t", sp.diff(f, t)), Output("L_x", grad(L, model.x)),
                Output("L_u", grad(L, model.u)), Output("L_t", sp.diff(L, t))],
        "point": [Output("Phi", Phi), Output("res", res)],
        "point_grad": [Output("Phi_x", grad(Phi, model.x)),
                       Output("Phi_u", grad(Phi, model.u)),
                       Output("Phi_t", sp.diff(Phi, t))],
    }


#: The four functions of every phase, in generation order.
FUNCTIONS = ("rhs", "jac", "point", "point_grad")


def reset_outputs(model: SymbolicModel, phase: SymbolicPhase) -> list[Output]:
    """R_i, its Jacobian R_x (n, n) and its time derivative R_t (n,) (symbolic).

    Generated as ``reset_{i}(x, u, p, t)`` for a phase with a reset only; u
    is in the signature of every generated function and unused here.
    """
    R = phase.reset
    return [Output("R", R), Output("R_x", R.jacobian(sp.Matrix(model.x)), matrix=True),
            Output("R_t", sp.diff(R, model.t))]


def model_key(model: SymbolicModel) -> str:
    """Hash of everything the generated code depends on (not the numbers).

    Parameter values and x0 are run-time inputs, so a sweep over them reuses
    the generated code; the expressions, the symbol order, the mpdopt
    version and the sources of the code generator and of this module (which
    forms the derivatives) are in the key, so a change of either never meets
    code it wrote before.
    """
    from .._version import __version__
    from . import codegen
    parts = [__version__, Path(codegen.__file__).read_text(encoding="utf-8"),
             Path(__file__).read_text(encoding="utf-8"), repr([s.name for s in model.x]),
             repr([s.name for s in model.u]), repr([s.name for s in model.p])]
    for ph in model.phases:
        parts += [sp.srepr(ph.rhs), sp.srepr(ph.mass), sp.srepr(ph.running),
                  sp.srepr(ph.point), sp.srepr(ph.residual)]
        if ph.reset is not None:  # (absent from the key of a model without resets)
            parts.append("reset " + sp.srepr(ph.reset))
    return source_hash(*parts)


def phase_bodies(model: SymbolicModel) -> list[int]:
    """For each phase, the index of the first phase with the same expressions.

    Two phases with equal f (or E and N), L, Φ, residual and reset differ
    only in numbers that are run-time inputs (duration, steps), so one
    compiled body serves both.
    """
    first: dict[tuple[str, ...], int] = {}
    return [first.setdefault(_phase_signature(ph), i) for i, ph in enumerate(model.phases)]


def _phase_signature(ph: SymbolicPhase) -> tuple[str, ...]:
    return (sp.srepr(ph.rhs), sp.srepr(ph.mass), sp.srepr(ph.running),
            sp.srepr(ph.point), sp.srepr(ph.residual), sp.srepr(ph.reset))


def compile_cost(model: SymbolicModel, phase: SymbolicPhase) -> tuple[int, str]:
    """Estimated size of a phase's first and second derivatives, and the key that costs most.

    For each expression e of f (E⁻¹N for the descriptor form), L, Φ and the
    residual, with S its tree size (:func:`~mpdopt_cli.symbolic.parse.tree_size`)
    and D the size of its derivative by the product and chain rules (a
    product of k varying factors has a derivative of k terms of k - 1 factors
    each), the estimate is v·D + v²·D²/S for the v = n + m + 1 variables: the
    Jacobian and the Hessian that compiling forms.  It is computed on the
    expression graph, so refusing a huge phase costs nothing like compiling it.
    """
    variables = set(model.x) | set(model.u) | {model.t}
    v = len(variables)
    keyed = [(e, "dynamics") for e in explicit_rhs(phase)]
    keyed += [(as_expr(phase.running), "cost.running"), (as_expr(phase.point), "cost.terminal")]
    keyed += [(e, "point_constraint.f") for e in phase.residual]
    total, worst, worst_key = 0, -1, "dynamics"
    for expr, key in keyed:
        size, dsize = tree_size(expr), _derivative_size(expr, variables)
        cost = v * dsize + v * v * dsize * dsize // max(size, 1)
        total += cost
        if cost > worst:
            worst, worst_key = cost, key
    if phase.mass is not None and worst_key == "dynamics":
        worst_key = "descriptor"
    return total, worst_key


def _derivative_size(expr: sp.Basic, variables: set[sp.Symbol]) -> int:
    """Tree size of d expr / d x (any one variable x), by the rules of differentiation."""
    size: dict[int, int] = {}
    deriv: dict[int, int] = {}
    keep = []
    stack: list[tuple[sp.Basic, bool]] = [(expr, False)]
    while stack:
        node, done = stack.pop()
        key = id(node)
        if not done:
            if key in size:
                continue
            keep.append(node)
            if node.args:
                stack.append((node, True))
                stack.extend((a, False) for a in node.args if id(a) not in size)
            else:
                size[key], deriv[key] = 1, int(node in variables)
            continue
        args = node.args
        size[key] = s = 1 + sum(size[id(a)] for a in args)
        varying = [a for a in args if deriv[id(a)]]
        if not varying:
            deriv[key] = 0
        elif node.is_Add:
            deriv[key] = sum(deriv[id(a)] for a in varying)
        elif node.is_Mul:
            deriv[key] = sum(s - size[id(a)] + deriv[id(a)] for a in varying)
        else:  # a power or a function: f'(a) (about the size of f(a)) times a'
            deriv[key] = s + sum(deriv[id(a)] for a in varying)
    return deriv[id(expr)]


def check_compile_cost(model: SymbolicModel, bodies: list[int] | None = None) -> None:
    """Refuse a phase whose derivatives would take too long to form (MAX_COMPILE_COST).

    Raises
    ------
    ProblemError
        Naming the phase's key that costs most (``phases[i].dynamics``,
        ``phases[i].descriptor``, ``phases[i].cost.running``, ...).
    """
    bodies = phase_bodies(model) if bodies is None else bodies
    for i, phase in enumerate(model.phases):
        if bodies[i] != i:
            continue  # compiled once, with the phase it repeats
        cost, key = compile_cost(model, phase)
        if cost > MAX_COMPILE_COST:
            what = ("E⁻¹N of the descriptor form" if key == "descriptor"
                    else "the expressions of this phase")
            raise ProblemError(
                f"{what} would be too costly to differentiate (an estimated {cost:.1e} "
                f"nodes of first and second derivatives; at most {MAX_COMPILE_COST:.0e})",
                file=model.source, path=f"phases[{i}].{key}",
                hint="write smaller expressions: fewer factors in a product, a mass matrix "
                     "with fewer state-dependent entries, or intermediate states")


def compile_model(model: SymbolicModel) -> CompiledModel:
    """Build the numeric model of every phase.

    Parameters
    ----------
    model : SymbolicModel

    Returns
    -------
    CompiledModel

    Raises
    ------
    ProblemError
        For a phase too costly to differentiate (:func:`check_compile_cost`).
    """
    bodies = phase_bodies(model)
    check_compile_cost(model, bodies)
    key = model_key(model)
    cache_name = f"model_{key}.json"
    cached = read_json(cache_name)
    sources = cached if cached and set(cached) == {"numpy", "numba"} else None
    fresh = sources is None
    if fresh:
        sources = {"numpy": [], "numba": []}
    phases = []
    k = 0
    compiled_funcs: list[dict[str, Callable]] = []
    for i, ph in enumerate(model.phases):
        j = bodies[i]
        names = FUNCTIONS + (("reset",) if ph.reset is not None else ())
        if j != i:
            if fresh:
                for dialect in ("numpy", "numba"):
                    sources[dialect].extend(_aliases(names, i, j))
            k += len(names)
            funcs = compiled_funcs[j]
        else:
            outs = phase_outputs(model, ph) if fresh else dict.fromkeys(names)
            if fresh and ph.reset is not None:
                outs["reset"] = reset_outputs(model, ph)
            funcs = {}
            for fname, olist in outs.items():
                label = f"{fname}_{i}"
                if fresh:
                    for dialect in ("numpy", "numba"):
                        sources[dialect].append(generate(label, olist, model.x, model.u,
                                                         model.p, model.t, dialect))
                ns = compile_source(sources["numpy"][k], NUMPY_PRELUDE, label)
                k += 1
                funcs[fname] = ns[label]
        compiled_funcs.append(funcs)
        phases.append(CompiledPhase(
            name=ph.name, steps=ph.steps, duration=ph.duration,
            optimize_duration=ph.optimize_duration, duration_bounds=ph.duration_bounds,
            rhs=funcs["rhs"], jac=funcs["jac"], point=funcs["point"],
            point_grad=funcs["point_grad"], n_residual=len(ph.residual),
            reset=funcs.get("reset")))
    if fresh:
        write_json(cache_name, sources)
    joined = {k: "\n\n".join(v) for k, v in sources.items()}
    return CompiledModel(symbolic=model, phases=phases, x0=model.x0.copy(),
                         p=model.p_values.copy(), sources=joined, key=key, bodies=bodies)


def _aliases(names: tuple[str, ...] | list[str], i: int, j: int) -> list[str]:
    """Source lines that make phase i's functions those of phase j (j < i)."""
    return [f"{name}_{i} = {name}_{j}" for name in names]


def _active_block(H: sp.Matrix) -> tuple[sp.Matrix, list[int]]:
    """The rows and columns of a symmetric H that are not identically zero."""
    active = [j for j in range(H.shape[0]) if any(e != 0 for e in H.row(j))]
    return H.extract(active, active), active


def _stage_weights(model: SymbolicModel, phase: SymbolicPhase):
    """wᵀf + c L of one RK4 stage, with its adjoint weights w (n,) and c ()."""
    weights = [sp.Symbol(f"weight {j}", real=True) for j in range(model.n + 1)]
    f = explicit_rhs(phase)
    e = sum((weights[j] * f[j] for j in range(model.n)), sp.Integer(0))
    return e + weights[-1] * as_expr(phase.running), weights


def adjoint_source(compiled: CompiledModel) -> str:
    """numba source of ``vjp_{i}`` for every phase: one RK4 stage's adjoint.

    ``vjp_{i}(x, u, pw, t, out_vx, out_vu) -> vt`` with pw = (p, w, c) gives
    ∇_x, ∇_u and ∂_t of wᵀf + c L, i.e. f_xᵀw + c L_x, f_uᵀw + c L_u and
    f_tᵀw + c L_t: the stage's vector-Jacobian product formed symbolically
    (its zeros and common factors never computed) instead of a Jacobian
    times a vector.  Cached beside the model's source, under its key.
    """
    def build() -> dict:
        model = compiled.symbolic
        bodies = compiled.bodies or list(range(len(model.phases)))
        parts = []
        for i, ph in enumerate(model.phases):
            if bodies[i] != i:
                parts.extend(_aliases(["vjp"], i, bodies[i]))
                continue
            e, weights = _stage_weights(model, ph)
            vu = sp.Matrix([sp.diff(e, s) for s in model.u]) if model.u else sp.zeros(0, 1)
            outs = [Output("vx", sp.Matrix([sp.diff(e, s) for s in model.x])),
                    Output("vu", vu), Output("vt", sp.diff(e, model.t))]
            parts.append(generate(f"vjp_{i}", outs, model.x, model.u,
                                  list(model.p) + weights, model.t, "numba"))
        return {"numba": "\n\n".join(parts)}

    return _cached_source(f"vjp_{compiled.key}.json", build, {"numba": str})["numba"]


def _cached_source(name: str, build: Callable[[], dict], kinds: dict[str, type]) -> dict:
    """The cached JSON document ``name``, or ``build()`` written there.

    A cached document counts only with each key of ``kinds`` holding a value
    of its type.
    """
    cached = read_json(name)
    if cached and all(isinstance(cached.get(k), t) for k, t in kinds.items()):
        return cached
    data = build()
    write_json(name, data)
    return data


def second_order_outputs(model: SymbolicModel, phase: SymbolicPhase
                         ) -> tuple[dict[str, tuple[list[Output], list[int]]], list[sp.Symbol]]:
    """Second derivatives of one phase over q = (x, u, t), for the stagewise Newton step.

    ``hess`` is ∇²_q (wᵀf + c L), the Hessian of one RK4 stage's
    contribution to a step's Hamiltonian, with the stage's adjoint weights
    w (n,) and c () as extra trailing parameters; ``point_hess`` is ∇²_q Φ.
    Time is among the variables because optimised durations move it.  Each
    is kept on its active block only: the entries of q it depends on
    nonlinearly (the stage kernel's congruences then run over that block).

    Returns
    -------
    outputs : dict of str to (list of Output, list of int)
        The function's outputs and the indices into q of its block.
    weights : list of sympy.Symbol
        The n + 1 extra parameters (w, then c), appended to ``model.p``.
    """
    q = list(model.x) + list(model.u) + [model.t]
    e, weights = _stage_weights(model, phase)
    stage, s_act = _active_block(sp.hessian(e, q))
    point, p_act = _active_block(sp.hessian(as_expr(phase.point), q))
    return ({"hess": ([Output("H", stage, matrix=True)], s_act),
             "point_hess": ([Output("H", point, matrix=True)], p_act)}, weights)


def reset_hessian_outputs(model: SymbolicModel, phase: SymbolicPhase
                          ) -> tuple[list[Output], list[int], list[sp.Symbol]]:
    """∇²_q (wᵀR) over q = (x, u, t) of a phase's reset R(x⁻, t), on its active block.

    The stagewise Newton step carries the value function's quadratic model
    through x⁺ = R(x⁻, t_s); besides R_x this takes the reset's curvature
    weighted by the adjoint after it, w = λ⁺ (n extra trailing parameters).

    Returns
    -------
    outputs : list of Output
    active : list of int
        Indices into q of the block (empty for a reset affine in x and t).
    weights : list of sympy.Symbol
    """
    q = list(model.x) + list(model.u) + [model.t]
    weights = [sp.Symbol(f"weight {j}", real=True) for j in range(model.n)]
    e = sum((weights[j] * phase.reset[j] for j in range(model.n)), sp.Integer(0))
    H, act = _active_block(sp.hessian(e, q))
    return [Output("H", H, matrix=True)], act, weights


def second_order_source(compiled: CompiledModel) -> tuple[str, dict[str, list[int]]]:
    """numba source of ``hess_{i}`` and ``point_hess_{i}`` for every phase.

    A phase i > 0 with a reset also gets ``reset_hess_{i}``
    (:func:`reset_hessian_outputs`).

    Generated on first use per model (differentiating twice is the costly
    part) and cached beside the model's own source, under the same key.

    Returns
    -------
    source : str
    active : dict of str to list of int
        Per function name, the indices into q = (x, u, t) of its block.
    """
    def build() -> dict:
        model = compiled.symbolic
        bodies = compiled.bodies or list(range(len(model.phases)))
        parts, active = [], {}
        for i, ph in enumerate(model.phases):
            if bodies[i] != i:
                names = ["hess", "point_hess"]
                if ph.reset is not None and bodies[i] > 0:
                    names.append("reset_hess")
                parts.extend(_aliases(names, i, bodies[i]))
                for fname in names:
                    active[f"{fname}_{i}"] = active[f"{fname}_{bodies[i]}"]
                if ph.reset is not None and bodies[i] == 0:
                    # phase 0 starts at x0 (its reset, if any, is never applied)
                    olist, act, rweights = reset_hessian_outputs(model, ph)
                    parts.append(generate(f"reset_hess_{i}", olist, model.x, model.u,
                                          list(model.p) + rweights, model.t, "numba"))
                    active[f"reset_hess_{i}"] = act
                continue
            outs, weights = second_order_outputs(model, ph)
            for fname, params in (("hess", list(model.p) + weights),
                                  ("point_hess", list(model.p))):
                olist, act = outs[fname]
                parts.append(generate(f"{fname}_{i}", olist, model.x, model.u, params,
                                      model.t, "numba"))
                active[f"{fname}_{i}"] = act
            if i and ph.reset is not None:  # (nothing new for a model without resets)
                olist, act, rweights = reset_hessian_outputs(model, ph)
                parts.append(generate(f"reset_hess_{i}", olist, model.x, model.u,
                                      list(model.p) + rweights, model.t, "numba"))
                active[f"reset_hess_{i}"] = act
        return {"numba": "\n\n".join(parts), "active": active}

    data = _cached_source(f"hess_{compiled.key}.json", build, {"numba": str, "active": dict})
    return data["numba"], data["active"]
