"""Lowering sympy expressions to Python source, in two dialects.

Both dialects share common subexpressions (``sympy.cse``) over every output
of one function and take the same arguments ``(x, u, p, t)``:

``numpy``
    Vectorised over a leading batch axis: ``x`` has shape (..., n), ``u``
    (..., m), ``t`` a scalar or shape (...); outputs are new arrays of shape
    (...,) + output shape, with the dtype of the inputs (so complex-step
    differentiation goes through).
``numba``
    Scalar code for one trajectory, numba-compatible: array outputs are
    written into buffers passed after the inputs (no allocation in the hot
    loop) and scalar outputs are returned.  It runs on float and complex
    scalars alike.

The source is generated from sympy trees built by the whitelisted parser,
never from a string of the problem file.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import sympy as sp
from sympy.printing.numpy import NumPyPrinter


@dataclass(frozen=True)
class Output:
    """One output of a generated function.

    Attributes
    ----------
    name : str
        Name used in the generated source.
    value : sympy.Matrix or sympy.Expr
        The expression(s); a scalar output is a plain expression, a vector a
        column matrix.
    matrix : bool
        A two-dimensional output (a Jacobian), even with one column.
    """

    name: str
    value: sp.Matrix | sp.Expr
    matrix: bool = False

    @property
    def shape(self) -> tuple[int, ...]:
        if isinstance(self.value, sp.MatrixBase):
            rows, cols = self.value.shape
            return (rows, cols) if self.matrix else (rows,)
        return ()

    def entries(self) -> list[tuple[tuple[int, ...], sp.Expr]]:
        if not isinstance(self.value, sp.MatrixBase):
            return [((), self.value)]
        rows, cols = self.value.shape
        if not self.matrix:
            return [((i,), self.value[i, 0]) for i in range(rows)]
        return [((i, j), self.value[i, j]) for i in range(rows) for j in range(cols)]


class _Printer(NumPyPrinter):
    """numpy printer that keeps integer powers exact.

    Small integer powers become products: numba raises a complex number to
    an integer through exp(k log z), which leaves an imaginary part of
    ~1e-16 |z|^k on a negative real base and so ruins a complex step
    (ε = 1e-30); a product is exact in both arithmetics.
    """

    #: Largest power written out as a product.
    MAX_PRODUCT = 8

    def _print_Pow(self, expr, rational=False):
        if expr.exp.is_Integer and expr.exp.is_negative:
            return f"1/({self._print(expr.base ** (-expr.exp))})"
        if expr.exp.is_Integer and 2 <= int(expr.exp) <= self.MAX_PRODUCT:
            base = self.parenthesize(expr.base, 1000)  # atom or parenthesised
            return "(" + "*".join([base] * int(expr.exp)) + ")"
        return super()._print_Pow(expr, rational=rational)

    # abs and sign of a real argument (symbolic/functions.py), written so that
    # a complex step goes through them analytically in both dialects:
    # sign(re z) is constant in the imaginary direction, and |x| = sign(x) x
    # carries iε sign(x) d where numpy's abs would return the modulus.
    # ``.real`` is an attribute of numpy arrays, Python and numba scalars alike.

    def _print_RealSign(self, expr):
        return f"numpy.sign(({self._print(expr.args[0])}).real)"

    def _print_RealAbs(self, expr):
        arg = self._print(expr.args[0])
        return f"(numpy.sign(({arg}).real)*({arg}))"


def as_expr(value) -> sp.Expr:
    """A sympy object (or a number) as a sympy expression; never a string.

    Strings from a problem file go through the whitelisted parser only.
    """
    if isinstance(value, str):
        raise TypeError("expression strings must go through parse_expression")
    return sp.sympify(value)  # safe: a sympy object or a number, never a string


def _arg_symbols(x: list[sp.Symbol], u: list[sp.Symbol], p: list[sp.Symbol],
                 t: sp.Symbol) -> dict[sp.Symbol, sp.Symbol]:
    """Map user symbols to safe generated names (a user may call a state `np`)."""
    mapping: dict[sp.Symbol, sp.Symbol] = {}
    for prefix, syms in (("x", x), ("u", u), ("p", p)):
        for i, s in enumerate(syms):
            mapping[s] = sp.Symbol(f"{prefix}_{i}", real=True)
    mapping[t] = sp.Symbol("t_", real=True)
    return mapping


def generate(name: str, outputs: list[Output], x: list[sp.Symbol], u: list[sp.Symbol],
             p: list[sp.Symbol], t: sp.Symbol, dialect: str) -> str:
    """Python source of one function computing ``outputs`` from (x, u, p, t).

    Parameters
    ----------
    name : str
        The function's name.
    outputs : list of Output
        What the function returns (numpy) or writes/returns (numba).
    x, u, p : list of sympy.Symbol
        State, input and parameter symbols, in vector order.
    t : sympy.Symbol
        Time.
    dialect : {"numpy", "numba"}

    Returns
    -------
    str
        The source of ``def name(x, u, p, t[, buffers...])``.
    """
    mapping = _arg_symbols(x, u, p, t)
    flat: list[sp.Expr] = []
    slots: list[tuple[int, tuple[int, ...]]] = []
    for k, out in enumerate(outputs):
        for idx, expr in out.entries():
            flat.append(as_expr(expr).xreplace(mapping))
            slots.append((k, idx))
    subs, reduced = sp.cse(flat, symbols=sp.numbered_symbols("c_"), optimizations="basic")

    # numpy's functions in both dialects: numba compiles them for float and
    # complex scalars alike (complex-step Hessian products), as fast as math's.
    printer = _Printer()
    used = set()
    for e in [s[1] for s in subs] + list(reduced):
        used |= {str(s) for s in as_expr(e).free_symbols}

    array_outs = [o for o in outputs if o.shape]
    scalar_outs = [o for o in outputs if not o.shape]
    if dialect == "numpy":
        args = "x, u, p, t"
    else:
        args = ", ".join(["x", "u", "p", "t"] + [f"out_{o.name}" for o in array_outs])
    lines = [f"def {name}({args}):"]
    sel = "[..., {i}]" if dialect == "numpy" else "[{i}]"
    for prefix, syms in (("x", x), ("u", u)):
        for i in range(len(syms)):
            if f"{prefix}_{i}" in used:
                lines.append(f"    {prefix}_{i} = {prefix}{sel.format(i=i)}")
    for i in range(len(p)):
        if f"p_{i}" in used:
            lines.append(f"    p_{i} = p[{i}]")
    lines.append("    t_ = t")
    for sym, expr in subs:
        lines.append(f"    {sym} = {printer.doprint(expr)}")

    if dialect == "numpy":
        lines.append("    shape_ = _batch_shape(x, u, t)")
        lines.append("    dtype_ = _result_dtype(x, u, p, t)")
        for o in outputs:
            lines.append(f"    {o.name} = numpy.zeros(shape_ + {o.shape!r}, dtype_)")
    else:
        for o in scalar_outs:
            lines.append(f"    {o.name} = 0.0")
    for (k, idx), expr in zip(slots, reduced):
        o = outputs[k]
        text = printer.doprint(expr)
        if dialect == "numpy":
            index = "[...]" if not idx else "[..., " + ", ".join(map(str, idx)) + "]"
            if expr == 0:
                continue  # already zero
            lines.append(f"    {o.name}{index} = {text}")
        else:
            if o.shape:
                lines.append(f"    out_{o.name}[{', '.join(map(str, idx))}] = {text}")
            else:
                lines.append(f"    {o.name} = {text}")
    if dialect == "numpy":
        lines.append(f"    return {', '.join(o.name for o in outputs)}"
                     + ("," if len(outputs) == 1 else ""))
    else:
        if len(scalar_outs) == 1:
            lines.append(f"    return {scalar_outs[0].name}")
        elif scalar_outs:
            lines.append(f"    return ({', '.join(o.name for o in scalar_outs)},)")
        else:
            lines.append("    return 0.0")
    return "\n".join(lines) + "\n"


NUMPY_PRELUDE = '''\
import numpy


def _batch_shape(x, u, t):
    return numpy.broadcast_shapes(numpy.shape(x)[:-1], numpy.shape(u)[:-1], numpy.shape(t))


def _result_dtype(x, u, p, t):
    return numpy.result_type(x, u, p, t, 1.0)

'''


def compile_source(source: str, prelude: str, label: str) -> dict[str, object]:
    """Turn generated source into functions.

    The source comes from :func:`generate` (sympy trees printed by sympy's
    printers), never from user text, so compiling it is safe.
    """
    namespace: dict[str, object] = {}
    code = compile(prelude + source, f"<mpdopt generated {label}>", "exec")
    exec(code, namespace)  # safe: source printed from whitelisted sympy trees
    return namespace


def source_hash(*parts: str) -> str:
    """A stable key for generated code (the compile cache uses it)."""
    h = hashlib.sha256()
    for part in parts:
        h.update(part.encode())
        h.update(b"\0")
    h.update(np.__version__.encode())
    return h.hexdigest()[:24]
