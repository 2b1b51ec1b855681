"""The functions and constants an expression in a problem file may use.

This table is the whole vocabulary of the expression language besides the
names a problem declares (states, controls, parameters and ``t``): the parser
(:mod:`mpdopt_cli.symbolic.parse`) looks every call up here and refuses
anything else, and the problem-file layer refuses to let a declared name
shadow one of these (:data:`mpdopt_cli.choices.RESERVED_NAMES`, which
lists the same names without importing sympy).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import sympy as sp


def _real_sign(x):
    """sign of the real part: real-valued, and constant under a complex step."""
    return np.sign(np.real(x))


class RealSign(sp.Function):
    """sign(x) of a real x (0 at 0), whose derivative is 0 everywhere.

    sympy's ``sign`` differentiates to ``2 DiracDelta(x)``, which no code
    printer can print; an optimiser only needs a defined value, and the
    derivative of a step function away from its jump is 0.
    """

    nargs = 1
    #: numpy implementation, for ``sympy.lambdify`` (plots, animations).
    _imp_ = staticmethod(_real_sign)

    @classmethod
    def eval(cls, x):  # safe: sympy's evaluation hook of a Function, no string
        if x.is_number:
            return sp.sign(x)
        if x.is_extended_positive:
            return sp.S.One
        if x.is_extended_negative:
            return sp.S.NegativeOne
        if x.could_extract_minus_sign():
            return -cls(-x)
        return None

    def fdiff(self, argindex=1):
        return sp.S.Zero

    def _eval_is_extended_real(self):
        return self.args[0].is_extended_real

    def _sympystr(self, printer):
        return f"sign({printer._print(self.args[0])})"


def _real_abs(x):
    """|x| as sign(re x) x: the same value for real x, and under a complex step
    x + iεd it gives |x| + iε sign(x) d (numpy's abs would give the modulus)."""
    return _real_sign(x) * x


class RealAbs(sp.Function):
    """|x| of a real x with the derivative sign(x) (0 at 0) and second derivative 0.

    sympy's ``Abs`` has the second derivative ``2 DiracDelta(x)``: the
    stagewise Hessians of ``ddp`` could not be generated.  The convention
    here is the derivative of |x| everywhere but at its kink, where it takes
    the subgradient 0.
    """

    nargs = 1
    _imp_ = staticmethod(_real_abs)

    @classmethod
    def eval(cls, x):  # safe: sympy's evaluation hook of a Function, no string
        if x.is_number:
            return sp.Abs(x)
        if x.is_extended_nonnegative:
            return x
        if x.is_extended_nonpositive:
            return -x
        if x.could_extract_minus_sign():
            return cls(-x)
        return None

    def fdiff(self, argindex=1):
        return RealSign(self.args[0])

    def _eval_is_extended_real(self):
        return self.args[0].is_extended_real

    def _eval_is_extended_nonnegative(self):
        return True if self.args[0].is_extended_real else None

    def _sympystr(self, printer):
        return f"abs({printer._print(self.args[0])})"

#: Function name -> (sympy constructor, number of arguments).  The names and
#: argument order are those of Python's :mod:`math` module (``atan2(y, x)``),
#: so an expression reads the same as it would in Python.  Every one has
#: printable derivatives of every order (``abs``: see :class:`RealAbs`).
FUNCTIONS: dict[str, tuple[Callable[..., sp.Expr], int]] = {
    "sin": (sp.sin, 1),
    "cos": (sp.cos, 1),
    "tan": (sp.tan, 1),
    "asin": (sp.asin, 1),
    "acos": (sp.acos, 1),
    "atan": (sp.atan, 1),
    "atan2": (sp.atan2, 2),
    "sinh": (sp.sinh, 1),
    "cosh": (sp.cosh, 1),
    "tanh": (sp.tanh, 1),
    "exp": (sp.exp, 1),
    "log": (sp.log, 1),
    "sqrt": (sp.sqrt, 1),
    "abs": (RealAbs, 1),
}

#: Constant name -> its exact sympy value (kept symbolic: ``5*pi/9`` stays exact).
CONSTANTS: dict[str, sp.Expr] = {
    "pi": sp.pi,
    "E": sp.E,
}
