"""The whitelisted expression parser: a string from a problem file -> sympy.

An expression is parsed by Python's own grammar (:func:`ast.parse` in
``"eval"`` mode) and the resulting tree is walked node by node against a
whitelist: numbers, the names the caller allows, the functions and constants
of :mod:`mpdopt_cli.symbolic.functions`, unary ``+``/``-`` and the binary
operators ``+ - * / **``.  Every other construct is refused with a message
naming it.  The sympy expression is built directly from the tree, so nothing
in a problem file is ever evaluated as code (no ``eval``, ``exec``,
``compile`` or ``sympify`` of the text).

The walk also refuses work explosions a short string could ask for
(``9**9**9``, ``10**100000``, ``((2*x)**999)**999``): numbers must stay within
the range of a double (constant subexpressions included, checked as each is
built), and a power is refused *before* sympy computes it when the numbers it
would create are too large.
"""

from __future__ import annotations

import ast
import math
import numbers
import warnings
from collections.abc import Callable, Mapping

import sympy as sp

from ..errors import ProblemError, did_you_mean
from .functions import CONSTANTS, FUNCTIONS

__all__ = ["parse_expression", "free_names", "tree_size", "MAX_LENGTH", "MAX_DEPTH",
           "MAX_EXPONENT", "MAX_NAME_EXPONENT", "MAX_NODES"]

#: Longest expression accepted, in characters.
MAX_LENGTH = 10_000
#: Deepest nesting accepted (calls, unary signs, powers, parenthesised groups
#: of different operators); long flat sums and products do not count.
MAX_DEPTH = 100
#: Largest |exponent| of a power whose base is not a plain name.
MAX_EXPONENT = 1000
#: Largest |exponent| of a power of a plain name (``v**n``, also as sympy
#: combines powers: ``(v**1000)**1000``).  Second derivatives hold n(n-1)
#: exactly and the generated code writes an integer as a 64-bit literal, so
#: n(n-1) < 2**63 needs |n| < 3e9; and |v**n| is beyond a double for
#: |v| >= 1.001 once n > 7e5.  1e6 keeps a margin on both.
MAX_NAME_EXPONENT = 10**6
#: Largest expression, in sympy nodes (symbols, numbers, operations), once
#: built: parameters substituted, powers and products combined.  Every node
#: is differentiated twice, so the cost of compiling grows faster than this;
#: the largest expression of the examples has 59.
MAX_NODES = 1000
#: Largest magnitude of a number, as for a double (about 1.8e308).
_LOG10_MAX = 308.0
_INT_MAX = 10**308

#: Builds the ProblemError (with file and key path) for a message.
_Fail = Callable[[str], ProblemError]

_NONFINITE = frozenset({sp.zoo, sp.nan, sp.oo, -sp.oo})

#: Refused node types -> the message (what the construct is called).
_REFUSED_NODES: dict[type, str] = {
    ast.Attribute: "attribute access is not allowed",
    ast.Subscript: "subscripts (indexing) are not allowed",
    ast.Slice: "slices are not allowed",
    ast.Lambda: "lambda expressions are not allowed",
    ast.ListComp: "comprehensions are not allowed",
    ast.SetComp: "comprehensions are not allowed",
    ast.DictComp: "comprehensions are not allowed",
    ast.GeneratorExp: "comprehensions (generator expressions) are not allowed",
    ast.JoinedStr: "f-strings are not allowed",
    ast.FormattedValue: "f-strings are not allowed",
    ast.Compare: "comparisons are not allowed",
    ast.BoolOp: "boolean operators ('and', 'or') are not allowed",
    ast.IfExp: "conditional expressions ('... if ... else ...') are not allowed",
    ast.NamedExpr: "assignment expressions (':=', walrus) are not allowed",
    ast.Starred: "starred expressions ('*') are not allowed",
    ast.Tuple: "tuples are not allowed",
    ast.List: "lists are not allowed",
    ast.Dict: "dictionaries are not allowed",
    ast.Set: "sets are not allowed",
    ast.Await: "'await' is not allowed",
    ast.Yield: "'yield' is not allowed",
    ast.YieldFrom: "'yield' is not allowed",
}

#: Refused binary and unary operators -> the message.
_REFUSED_OPS: dict[type, str] = {
    ast.FloorDiv: "floor division '//' is not allowed (use '/')",
    ast.Mod: "the modulo operator '%' is not allowed",
    ast.MatMult: "matrix multiplication '@' is not allowed",
    ast.BitOr: "the bitwise operator '|' is not allowed",
    ast.BitAnd: "the bitwise operator '&' is not allowed",
    ast.BitXor: "the bitwise operator '^' is not allowed (write powers as '**')",
    ast.LShift: "the bitwise operator '<<' is not allowed",
    ast.RShift: "the bitwise operator '>>' is not allowed",
    ast.Invert: "the bitwise operator '~' is not allowed",
    ast.Not: "the boolean operator 'not' is not allowed",
}


def free_names(expr: sp.Expr) -> set[str]:
    """Names of the free symbols of an expression.

    Parameters
    ----------
    expr : sympy.Expr

    Returns
    -------
    set of str
        E.g. ``{"theta", "t"}`` for ``sin(theta) * t``.
    """
    return {s.name for s in expr.free_symbols if isinstance(s, sp.Symbol)}


def parse_expression(source: str | int | float, names: Mapping[str, sp.Expr], *,
                     file: str | None = None, path: str | None = None) -> sp.Expr:
    """Turn an expression of a problem file into a sympy expression.

    Parameters
    ----------
    source : str, int or float
        Python-style arithmetic (``"(k/R)*tau - sin(theta)**2"``) or a plain
        number.  ``bool`` and non-finite numbers are refused.
    names : mapping of str to sympy.Expr
        The identifiers allowed here and what each stands for: a symbol (a
        state, a control, ``t``) or an already parsed value (a parameter).
        ``t`` is allowed only if it is in this mapping.  A declared name is
        looked up before the constants ``pi`` and ``E``.
    file : str, optional
        The problem file, for error messages.
    path : str, optional
        The key path inside the file (``phases[1].dynamics.dphi``), for error
        messages.

    Returns
    -------
    sympy.Expr
        Integers become :class:`sympy.Integer`, decimals :class:`sympy.Float`
        (the double's exact value) and ``a/b`` of integers an exact rational,
        so ``5*pi/9`` stays exact.

    Raises
    ------
    ProblemError
        For any input that is not a valid expression: a syntax error (with a
        caret under the column), an unknown name (with a "did you mean"), a
        construct outside the whitelist, a division by zero, a number beyond
        the range of a double, a constant that is not real, or an expression
        too long or too deeply nested.  No other exception escapes for any
        string.
    """
    def fail(message: str) -> ProblemError:
        return ProblemError(message, file=file, path=path)

    if isinstance(source, bool):
        raise fail("expected an expression or a number, got a boolean")
    if isinstance(source, numbers.Integral):
        return _checked_number(sp.Integer(int(source)), fail)
    if isinstance(source, numbers.Real):
        value = float(source)
        if not math.isfinite(value):
            raise fail(f"the number {value!r} is not finite")
        return _checked_number(sp.Float(value), fail)
    if not isinstance(source, str):
        raise fail("expected an expression (a string) or a number, "
                   f"got {type(source).__name__}")

    if len(source) > MAX_LENGTH:
        raise fail(f"expression is too long ({len(source)} characters; "
                   f"at most {MAX_LENGTH})")
    text = source.strip()
    if not text:
        raise fail("empty expression")
    tree = _parse_tree(text, fail)
    # Counted before sympy sees it: building costs milliseconds per
    # function call, so a long product of sines took seconds to refuse.
    written = sum(isinstance(n, ast.expr) for n in ast.walk(tree))
    if written > MAX_NODES:
        raise fail(_too_large(written))
    expr = _Builder(text, names, fail).build(tree.body, 1)[0]
    size = tree_size(expr)
    if size > MAX_NODES:
        raise fail(_too_large(size))
    return expr


def _too_large(size: int) -> str:
    return (f"expression is too large ({size:,} operations, names and numbers; at most "
            f"{MAX_NODES:,}): it is differentiated twice when compiled")


def tree_size(expr: sp.Basic) -> int:
    """Number of nodes of ``expr`` written out as a tree (shared parts counted each time).

    The count is what differentiation and code generation walk; it is
    computed on the expression's graph (each distinct subexpression once),
    so it is cheap even when the tree it counts is astronomically large.
    """
    sizes: dict[int, int] = {}
    stack: list[tuple[sp.Basic, bool]] = [(expr, False)]
    keep = []  # holds the nodes whose id() is a key, so no id is reused
    while stack:
        node, done = stack.pop()
        key = id(node)
        if done:
            sizes[key] = 1 + sum(sizes[id(a)] for a in node.args)
        elif key not in sizes:
            keep.append(node)
            if node.args:
                stack.append((node, True))
                stack.extend((a, False) for a in node.args if id(a) not in sizes)
            else:
                sizes[key] = 1
    return sizes[id(expr)]


def _parse_tree(text: str, fail: _Fail) -> ast.Expression:
    """Python's grammar, with its errors turned into ProblemErrors."""
    try:
        # The compiler warns about things like "1 is 1"; those constructs are
        # refused by the walk anyway, and a warning must not become an error.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return ast.parse(text, mode="eval")
    except SyntaxError as exc:
        raise fail(_syntax_message(text, exc)) from exc
    except (RecursionError, MemoryError) as exc:
        raise fail(f"expression is nested too deeply or too long to parse "
                   f"(at most {MAX_DEPTH} levels of nesting)") from exc
    except ValueError as exc:  # e.g. a NUL character
        raise fail(f"cannot parse expression: {exc}") from exc


def _syntax_message(text: str, exc: SyntaxError) -> str:
    """"syntax error: ..." with the offending line and a caret under the column."""
    lines = text.splitlines() or [text]
    lineno = exc.lineno if exc.lineno and 1 <= exc.lineno <= len(lines) else 1
    line = lines[lineno - 1].replace("\t", " ")
    offset = exc.offset if exc.offset and exc.offset >= 1 else 1
    offset = min(offset, len(line) + 1)
    where = f" (line {lineno})" if len(lines) > 1 else ""
    return (f"syntax error in expression{where}: {exc.msg}\n"
            f"    {line}\n    {' ' * (offset - 1)}^")


def _checked_number(value: sp.Expr, fail: _Fail) -> sp.Expr:
    """Refuse a sympy number outside the range of a double."""
    if value.is_Rational:
        p, q = int(value.p), int(value.q)
        if abs(p) > _INT_MAX or q > _INT_MAX:
            # str() of a huge int is slow (and limited); its log10 is not.
            digits = int(math.log10(abs(p))) + 1
            what = (f"a {digits}-digit number" if q == 1
                    else "a fraction with a huge numerator or denominator")
            raise fail(f"{what} is out of the range of a double "
                       "(magnitude at most about 1e308)")
    elif value.is_Float:
        magnitude = float(abs(value))
        if not math.isfinite(magnitude) or magnitude > 1e308:
            raise fail("a number is out of the range of a double (magnitude at most about 1e308)")
    return value


def _log10_size(expr: sp.Expr) -> float:
    """Upper bound of log10 of the numbers sympy creates raising ``expr`` to a power.

    sympy distributes an integer power over a product and multiplies powers,
    ``(2*sqrt(3)*x)**n = 2**n * 3**(n/2) * x**n``, so the size of the result's
    numbers is about this bound times |n|.
    """
    if expr.is_Rational:
        return math.log10(max(abs(int(expr.p)), int(expr.q), 1))
    if expr.is_Float:
        magnitude = float(abs(expr))
        return math.log10(magnitude) if magnitude > 1.0 else 0.0
    if expr.is_Pow:
        base, exponent = expr.args
        size = _log10_size(base)
        return size * float(abs(exponent)) if exponent.is_Number else size
    if expr.is_Mul:
        return sum(_log10_size(a) for a in expr.args)
    if expr.is_Add:
        return max(_log10_size(a) for a in expr.args)
    return 0.0


def _short_list(items, limit: int = 20) -> str:
    items = list(items)
    text = ", ".join(items[:limit])
    return text + (", ..." if len(items) > limit else "")


class _Builder:
    """Walks an ``ast`` tree against the whitelist, building sympy.

    :meth:`build` returns ``(expr, constant)`` where ``constant`` says the
    expression has no free symbols (tracked here so that it costs nothing).
    """

    def __init__(self, text: str, names: Mapping[str, sp.Expr], fail: _Fail) -> None:
        self.text = text
        self.names = names
        self._fail = fail

    # -- errors -----------------------------------------------------------
    def fail(self, message: str, node: ast.AST | None = None) -> ProblemError:
        segment = ast.get_source_segment(self.text, node) if node is not None else None
        if segment and segment != self.text:
            segment = " ".join(segment.split())
            if len(segment) > 60:
                segment = segment[:57] + "..."
            message = f"{message}: '{segment}'"
        return self._fail(message)

    # -- the walk ---------------------------------------------------------
    def build(self, node: ast.AST, depth: int) -> tuple[sp.Expr, bool]:
        if depth > MAX_DEPTH:
            raise self.fail(f"expression is nested too deeply (more than {MAX_DEPTH} levels)")
        if isinstance(node, ast.Constant):
            return self._constant(node), True
        if isinstance(node, ast.Name):
            return self._name(node)
        if isinstance(node, ast.UnaryOp):
            return self._unary(node, depth)
        if isinstance(node, ast.BinOp):
            if isinstance(node.op, (ast.Add, ast.Sub)):
                return self._sum(node, depth)
            if isinstance(node.op, (ast.Mult, ast.Div)):
                return self._product(node, depth)
            if isinstance(node.op, ast.Pow):
                return self._power(node, depth)
            raise self.fail(_REFUSED_OPS.get(type(node.op), "this operator is not allowed"), node)
        if isinstance(node, ast.Call):
            return self._call(node, depth)
        message = _REFUSED_NODES.get(type(node), f"'{type(node).__name__}' is not allowed")
        raise self.fail(message, node)

    def _constant(self, node: ast.Constant) -> sp.Expr:
        value = node.value
        if isinstance(value, bool):
            raise self.fail("booleans (True/False) are not allowed", node)
        if isinstance(value, int):
            return _checked_number(sp.Integer(value), lambda m: self.fail(m, node))
        if isinstance(value, float):
            if not math.isfinite(value):
                raise self.fail("the number is out of the range of a double "
                                "(magnitude at most about 1e308)", node)
            return sp.Float(value)
        if isinstance(value, complex):
            raise self.fail("complex numbers are not allowed", node)
        if isinstance(value, str):
            raise self.fail("strings are not allowed", node)
        if isinstance(value, bytes):
            raise self.fail("bytes are not allowed", node)
        raise self.fail(f"'{value!r}' is not allowed", node)

    def _name(self, node: ast.Name) -> tuple[sp.Expr, bool]:
        name = node.id
        if name in self.names:
            value = self.names[name]
            if isinstance(value, numbers.Real) and not isinstance(value, bool):
                value = sp.Integer(value) if isinstance(value, numbers.Integral) else sp.Float(float(value))
            return value, not value.free_symbols
        if name in CONSTANTS:
            return CONSTANTS[name], True
        if name in FUNCTIONS:
            raise self.fail(f"'{name}' is a function; call it, e.g. '{name}(x)'", node)
        hint = did_you_mean(name, [*self.names, *FUNCTIONS, *CONSTANTS])
        if not hint:
            declared = (f"the names {_short_list(self.names)}" if self.names
                        else "no declared names")
            hint = (f"; allowed here: {declared}, the constants "
                    f"{', '.join(CONSTANTS)} and the functions {', '.join(FUNCTIONS)}")
        raise self._fail(f"unknown name '{name}'{hint}")

    def _unary(self, node: ast.UnaryOp, depth: int) -> tuple[sp.Expr, bool]:
        if not isinstance(node.op, (ast.UAdd, ast.USub)):
            raise self.fail(_REFUSED_OPS.get(type(node.op), "this operator is not allowed"), node)
        value, const = self.build(node.operand, depth + 1)
        if isinstance(node.op, ast.UAdd):
            return value, const
        return self._checked(self._apply(lambda v: -v, value, node=node), const, node), const

    def _chain(self, node: ast.BinOp, ops: tuple[type, ...]) -> list[tuple[ast.operator | None, ast.AST]]:
        """Operands of a left-associative chain ``a op b op c``, left to right.

        Walked as a loop, so a long flat sum costs no nesting depth.
        """
        chain: list[tuple[ast.operator | None, ast.AST]] = []
        while isinstance(node, ast.BinOp) and isinstance(node.op, ops):
            chain.append((node.op, node.right))
            node = node.left
        chain.append((None, node))
        chain.reverse()
        return chain

    def _sum(self, node: ast.BinOp, depth: int) -> tuple[sp.Expr, bool]:
        terms, const = [], True
        for op, operand in self._chain(node, (ast.Add, ast.Sub)):
            value, c = self.build(operand, depth + 1)
            terms.append(-value if isinstance(op, ast.Sub) else value)
            const = const and c
        return self._checked(self._apply(sp.Add, *terms, node=node), const, node), const

    def _product(self, node: ast.BinOp, depth: int) -> tuple[sp.Expr, bool]:
        # a / b is a * b**-1 in sympy; one Mul of all factors avoids the
        # quadratic cost of building a long product pairwise.
        factors, const = [], True
        for op, operand in self._chain(node, (ast.Mult, ast.Div)):
            value, c = self.build(operand, depth + 1)
            const = const and c
            if isinstance(op, ast.Div):
                if value.is_zero:
                    raise self.fail("division by zero", node)
                value = self._apply(lambda v: sp.Pow(v, -1), value, node=node)
            factors.append(value)
        return self._checked(self._apply(sp.Mul, *factors, node=node), const, node), const

    def _power(self, node: ast.BinOp, depth: int) -> tuple[sp.Expr, bool]:
        base, cb = self.build(node.left, depth + 1)
        exponent, ce = self.build(node.right, depth + 1)
        if exponent.is_Number and not (base.is_Number and base in (0, 1, -1)):
            size = float(abs(exponent))
            if size > MAX_EXPONENT and not base.is_Symbol:
                raise self.fail(f"the exponent is too large (|exponent| at most "
                                f"{MAX_EXPONENT} unless the base is a plain name)", node)
            if _log10_size(base) * size > _LOG10_MAX:
                raise self.fail("the result of this power is too large (numbers "
                                "beyond the range of a double, about 1e308)", node)
        if base.is_zero and exponent.is_negative:
            raise self.fail("division by zero (zero raised to a negative power)", node)
        result = self._apply(lambda a, b: a ** b, base, exponent, node=node)
        return self._checked(result, cb and ce, node), cb and ce

    def _call(self, node: ast.Call, depth: int) -> tuple[sp.Expr, bool]:
        allowed = ", ".join(FUNCTIONS)
        if not isinstance(node.func, ast.Name):
            raise self.fail(f"only the functions {allowed} may be called", node)
        name = node.func.id
        if name not in FUNCTIONS:
            if name in self.names or name in CONSTANTS:
                raise self.fail(f"'{name}' is not a function; the functions are {allowed}", node)
            hint = did_you_mean(name, FUNCTIONS) or f"; the functions are {allowed}"
            raise self._fail(f"unknown function '{name}'{hint}")
        for keyword in node.keywords:
            if keyword.arg is None:
                raise self.fail(f"'**' arguments are not allowed in a call of '{name}'", node)
            raise self.fail(f"keyword arguments are not allowed in a call of '{name}'", node)
        if any(isinstance(arg, ast.Starred) for arg in node.args):
            raise self.fail(f"starred arguments ('*args') are not allowed in a call of '{name}'", node)
        fn, arity = FUNCTIONS[name]
        if len(node.args) != arity:
            plural = "argument" if arity == 1 else "arguments"
            raise self.fail(f"{name}() takes {arity} {plural}, got {len(node.args)}", node)
        args, const = [], True
        for arg in node.args:
            value, c = self.build(arg, depth + 1)
            args.append(value)
            const = const and c
        return self._checked(self._apply(fn, *args, node=node), const, node), const

    # -- checks -----------------------------------------------------------
    def _apply(self, fn, *args: sp.Expr, node: ast.AST) -> sp.Expr:
        """Call sympy; whatever it raises becomes a ProblemError about ``node``."""
        try:
            return fn(*args)
        except ProblemError:
            raise
        except Exception as exc:  # sympy's failures are many and untyped
            raise self.fail(f"cannot evaluate this ({type(exc).__name__}: {exc})", node) from exc

    def _checked(self, value: sp.Expr, constant: bool, node: ast.AST) -> sp.Expr:
        """Refuse a value that is not finite, too large, or (if constant) not real.

        Every operand was checked when it was built, so a non-finite value can
        only have been made by this node: it is the value itself or one of its
        direct arguments (``x/0`` is ``zoo*x``).
        """
        if value in _NONFINITE or any(a in _NONFINITE for a in value.args):
            raise self.fail("the expression is not finite (a division by zero, or a "
                            "function at a singular point)", node)
        # New numbers appear as the value itself, a numeric term of a sum or
        # the coefficient of a product (sympy keeps that first in a Mul).
        for part in (value, *value.args):
            if (part.is_Pow and part.exp.is_Number
                    and abs(float(part.exp)) > MAX_NAME_EXPONENT):
                raise self.fail(f"the exponent is too large (|exponent| at most "
                                f"{MAX_NAME_EXPONENT:.0e})", node)
            number = part.args[0] if part.is_Mul else part
            if number.is_Number:
                _checked_number(number, lambda m: self.fail(m, node))
        if constant and not value.is_Number:
            if value.is_extended_real is False:
                raise self.fail("this is not a real number", node)
            # Every constant operand was within range, so this evaluation is
            # cheap; a constant left out of range here (exp(exp(exp(100))))
            # would make any later numeric evaluation overflow or never end.
            approx = self._apply(lambda v: complex(v.evalf(15)), value, node=node)
            # (Parts compared one by one: abs() of a huge complex overflows.)
            if not (abs(approx.real) <= 1e308 and abs(approx.imag) <= 1e308):
                raise self.fail("the value of this constant is out of the range of a "
                                "double (magnitude at most about 1e308)", node)
            # sympy cannot always decide realness ((-0.5)**tanh(2)); the value can.
            if abs(approx.imag) > 1e-10 * max(1.0, abs(approx.real)):
                raise self.fail("this is not a real number", node)
        return value
