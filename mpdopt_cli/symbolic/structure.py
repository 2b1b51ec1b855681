"""Structure of a symbolic model that decides how it is best solved."""

from __future__ import annotations

import sympy as sp

from .codegen import as_expr
from .compile import explicit_rhs
from .functions import RealAbs, RealSign
from .model import SymbolicModel

#: Functions whose derivatives are only piecewise defined: a J that holds
#: one is not a quadratic, whatever its second derivatives (zero) say.
_KINKED = (RealAbs, RealSign)


def linear_quadratic(model: SymbolicModel) -> bool:
    """Whether the discrete J is exactly quadratic in the inputs.

    True when every phase's f is affine in (x, u) (the descriptor form's
    E⁻¹N included), its residual affine, its running and point costs of
    constant Hessian in (x, u), and no duration is optimised: RK4 of an
    affine system is affine in (x_k, u_k), so J(U) is a quadratic and one
    Newton step reaches its minimum at any penalty weight.  Time may enter
    anywhere.  A kinked function (``abs``) anywhere rules it out.
    """
    v = list(model.x) + list(model.u)
    names = set(v)

    def depends(e: sp.Expr) -> bool:
        return bool(as_expr(e).free_symbols & names)

    for ph in model.phases:
        if ph.optimize_duration:
            return False
        exprs = [as_expr(e) for e in [*explicit_rhs(ph), *ph.residual, ph.running, ph.point]]
        if any(e.has(*_KINKED) for e in exprs):
            return False
        first = [sp.diff(e, a) for e in list(explicit_rhs(ph)) + list(ph.residual) for a in v]
        if any(depends(d) for d in first):
            return False
        for cost in (as_expr(ph.running), as_expr(ph.point)):
            if any(depends(sp.diff(cost, a, b)) for a in v for b in v):
                return False
    return True
