"""Lowering expressions to a tape: a program for one fixed interpreter.

A tape is what :mod:`~mpdopt_cli.symbolic.codegen` prints, as data instead of
source: each operation of a function becomes one instruction of a register
machine,

    ``code[k] = (opcode, dst, a, b)``  (int32)

with the numbers in a float64 constant table.  Instructions load the
inputs (x, u, p, t) into registers, combine registers, and store registers
into the function's output vector (every output flattened in order, a matrix
row-major; entries not stored are zero).  The interpreter
(:mod:`mpdopt_cli.backends.tape_vm`) is one compiled function for every
model, so a new model costs the lowering below (milliseconds) and no
compilation.

Two lowerings share the instruction set:

:func:`lower`
    sympy expressions after ``sympy.cse``, node by node.
:func:`lower_source`
    the syntax tree of a function of the numba dialect that codegen
    printed (``ast.parse``, never executed).  Python and numba evaluate
    an expression in the order of its tree, so the tape rounds exactly as
    the compiled backend does; :func:`model_program` uses it, and the
    tape backend's J and gradient are those of the numba backend, bit for
    bit.

The arithmetic is that of the numba dialect: integer powers are products
(exact under a complex step), ``abs`` and ``sign`` of a real argument are
sign(re x)·x and sign(re x) (:mod:`~mpdopt_cli.symbolic.functions`), and the
interpreter runs on float64 or complex128 registers alike.  Both lowerings
accept only the nodes the whitelisted vocabulary produces and refuse anything
else with :class:`TapeError`.
"""

from __future__ import annotations

import ast
import hashlib
import math
import operator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import sympy as sp

from ..cache import read_json, write_json
from .codegen import Output, as_expr
from .functions import RealAbs, RealSign

# Opcodes.  Loads: dst = input[a].  Unary: dst = f(reg[a]).  Binary:
# dst = reg[a] op reg[b].  POWI: dst = reg[a] ** b (b an integer >= 2, by
# products).  ST: out[dst] = reg[a].
LX, LU, LP, LT, LC = 0, 1, 2, 3, 4
ADD, SUB, MUL, DIV, NEG = 5, 6, 7, 8, 9
POWI, POWF, SQRT = 10, 11, 12
SIN, COS, TAN, ASIN, ACOS, ATAN, ATAN2 = 13, 14, 15, 16, 17, 18, 19
SINH, COSH, TANH, EXP, LOG = 20, 21, 22, 23, 24
SIGN, ABS = 25, 26
ST = 27
#: Instructions that read one register (``a``) and write ``dst``.
UNARY_OPS = {sp.sin: SIN, sp.cos: COS, sp.tan: TAN, sp.asin: ASIN, sp.acos: ACOS,
             sp.atan: ATAN, sp.sinh: SINH, sp.cosh: COSH, sp.tanh: TANH, sp.exp: EXP,
             sp.log: LOG, RealSign: SIGN, RealAbs: ABS}
OPCODE_NAMES = {v: k for k, v in dict(
    LX=LX, LU=LU, LP=LP, LT=LT, LC=LC, ADD=ADD, SUB=SUB, MUL=MUL, DIV=DIV, NEG=NEG, POWI=POWI,
    POWF=POWF, SQRT=SQRT, SIN=SIN, COS=COS, TAN=TAN, ASIN=ASIN, ACOS=ACOS, ATAN=ATAN,
    ATAN2=ATAN2, SINH=SINH, COSH=COSH, TANH=TANH, EXP=EXP, LOG=LOG, SIGN=SIGN, ABS=ABS,
    ST=ST).items()}


class TapeError(ValueError):
    """An expression the tape cannot represent (the caller uses generated code instead)."""


@dataclass
class Tape:
    """One function as a register program.

    Attributes
    ----------
    code : ndarray, shape (K, 4), int32
        (opcode, dst, a, b) per instruction; LC's ``a`` indexes ``consts``.
    consts : ndarray, float64
    n_reg : int
        Registers the program uses.
    n_out : int
        Length of the output vector.
    """

    code: np.ndarray
    consts: np.ndarray
    n_reg: int
    n_out: int


class _Lowering:
    """The state of one lowering: registers, instructions, constants."""

    def __init__(self, inputs: dict[sp.Symbol, tuple[int, int]]) -> None:
        self.inputs = inputs
        self.code: list[tuple[int, int, int, int]] = []
        self.consts: list[float] = []
        self.const_index: dict[float, int] = {}
        self.memo: dict[sp.Basic, int] = {}
        self.n_reg = 0

    def emit(self, op: int, a: int = 0, b: int = 0) -> int:
        dst = self.n_reg
        self.n_reg += 1
        self.code.append((op, dst, a, b))
        return dst

    def const(self, value: float) -> int:
        key = float(value)
        if key not in self.const_index:
            self.const_index[key] = len(self.consts)
            self.consts.append(key)
        return self.emit(LC, self.const_index[key])

    def lower(self, expr: sp.Basic) -> int:
        reg = self.memo.get(expr)
        if reg is None:
            reg = self._lower(expr)
            self.memo[expr] = reg
        return reg

    def _lower(self, e: sp.Basic) -> int:
        if e.is_Symbol:
            if e not in self.inputs:
                raise TapeError(f"unknown symbol {e}")
            op, index = self.inputs[e]
            return self.emit(op, index)
        if e.is_number:  # a number, pi, E, or a function of numbers only
            if not (e.is_extended_real and e.is_finite):
                raise TapeError(f"the number {e} is not a finite real")
            return self.const(float(e))
        if e.is_Add:
            return self._add(e.args)
        if e.is_Mul:
            return self._mul(e.args)
        if e.is_Pow:
            return self._pow(e.base, e.exp)
        if e.func is sp.atan2:
            return self.emit(ATAN2, self.lower(e.args[0]), self.lower(e.args[1]))
        op = UNARY_OPS.get(e.func)
        if op is not None and len(e.args) == 1:
            return self.emit(op, self.lower(e.args[0]))
        raise TapeError(f"no instruction for {type(e).__name__}")

    def _add(self, args) -> int:
        # Terms with a factor -1 are subtracted (as the printer writes a - b).
        pos, neg = [], []
        for a in args:
            c, rest = a.as_coeff_Mul()
            if c == -1:
                neg.append(rest)
            else:
                pos.append(a)
        if not pos:
            acc = self.emit(NEG, self._add_all(neg))
            return acc
        acc = self._add_all(pos)
        for term in neg:
            acc = self.emit(SUB, acc, self.lower(term))
        return acc

    def _add_all(self, terms) -> int:
        acc = self.lower(terms[0])
        for term in terms[1:]:
            acc = self.emit(ADD, acc, self.lower(term))
        return acc

    def _mul(self, args) -> int:
        coeff = sp.Integer(1)
        num, den = [], []
        for a in args:
            if a.is_Number:
                coeff *= a
            elif a.is_Pow and a.exp.is_Number and a.exp.is_negative:
                den.append(a.base ** (-a.exp))
            else:
                num.append(a)
        if coeff.is_Rational and coeff.q != 1:  # p/q x: x*p/q as the printer
            den.append(sp.Integer(coeff.q))
            coeff = sp.Integer(coeff.p)
        acc = None
        for f in num:
            r = self.lower(f)
            acc = r if acc is None else self.emit(MUL, acc, r)
        negate = coeff == -1
        if coeff != 1 and not negate:
            c = self.const(float(coeff))
            acc = c if acc is None else self.emit(MUL, c, acc)
        if acc is None:
            acc = self.const(1.0)
        if den:
            d = None
            for f in den:
                r = self.lower(f)
                d = r if d is None else self.emit(MUL, d, r)
            acc = self.emit(DIV, acc, d)
        return self.emit(NEG, acc) if negate else acc

    def _pow(self, base, exp) -> int:
        if exp.is_Integer:
            k = int(exp)
            if k == 0:
                return self.const(1.0)
            b = self.lower(base)
            r = b if abs(k) == 1 else self.emit(POWI, b, abs(k))
            return self.emit(DIV, self.const(1.0), r) if k < 0 else r
        if exp == sp.Rational(1, 2):
            return self.emit(SQRT, self.lower(base))
        if exp == sp.Rational(-1, 2):
            return self.emit(DIV, self.const(1.0), self.emit(SQRT, self.lower(base)))
        return self.emit(POWF, self.lower(base), self.lower(exp))


def lower(outputs: list[Output], x: list[sp.Symbol], u: list[sp.Symbol], p: list[sp.Symbol],
          t: sp.Symbol) -> Tape:
    """The tape of one function computing ``outputs`` from (x, u, p, t).

    Parameters
    ----------
    outputs : list of Output
        As for :func:`~mpdopt_cli.symbolic.codegen.generate`; they are stored
        one after the other into the output vector, matrices row-major.
    x, u, p : list of sympy.Symbol
        Input symbols, in vector order.
    t : sympy.Symbol

    Raises
    ------
    TapeError
        For a node with no instruction (none of the whitelisted functions).
    """
    inputs: dict[sp.Symbol, tuple[int, int]] = {}
    for op, syms in ((LX, x), (LU, u), (LP, p)):
        for i, s in enumerate(syms):
            inputs[s] = (op, i)
    inputs[t] = (LT, 0)
    flat = [as_expr(e) for o in outputs for _, e in o.entries()]
    subs, reduced = sp.cse(flat, symbols=sp.numbered_symbols("tape_c"), optimizations="basic")
    low = _Lowering(inputs)
    for sym, expr in subs:
        low.memo[sym] = low.lower(expr)
    for k, expr in enumerate(reduced):
        if expr == 0:
            continue  # the interpreter zeroes the output vector first
        low.code.append((ST, k, low.lower(expr), 0))
    code = np.array(low.code, dtype=np.int32).reshape(-1, 4)
    return Tape(code=code, consts=np.array(low.consts, float), n_reg=max(low.n_reg, 1),
                n_out=len(flat))


def disassemble(tape: Tape) -> str:
    """A readable listing (for debugging and the documentation)."""
    lines = []
    for op, dst, a, b in tape.code.tolist():
        name = OPCODE_NAMES[op]
        if op == LC:
            lines.append(f"r{dst} = {tape.consts[a]!r}")
        elif op in (LX, LU, LP):
            lines.append(f"r{dst} = {'xup'[op]}[{a}]")
        elif op == LT:
            lines.append(f"r{dst} = t")
        elif op == ST:
            lines.append(f"out[{dst}] = r{a}")
        elif op == POWI:
            lines.append(f"r{dst} = r{a} ** {b}")
        elif op in (ADD, SUB, MUL, DIV, POWF, ATAN2):
            lines.append(f"r{dst} = {name}(r{a}, r{b})")
        else:
            lines.append(f"r{dst} = {name}(r{a})")
    return "\n".join(lines)


# ---------------------------------------------------------------------------
# Lowering the printed functions: the compiled backend's arithmetic, exactly.

#: numpy functions of the numba dialect (codegen's printer) and their opcodes.
_NUMPY_FUNCS = {"sin": SIN, "cos": COS, "tan": TAN, "arcsin": ASIN, "arccos": ACOS,
                "arctan": ATAN, "sinh": SINH, "cosh": COSH, "tanh": TANH, "exp": EXP,
                "log": LOG, "sqrt": SQRT}
_NUMPY_CONSTS = {"pi": math.pi, "e": math.e}
_BINOPS = {ast.Add: ADD, ast.Sub: SUB, ast.Mult: MUL, ast.Div: DIV}
_FOLD = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul,
         ast.Div: operator.truediv, ast.Pow: operator.pow}


class _SourceLowering(_Lowering):
    """Lowers the body of one generated function (numba dialect), node by node.

    Python evaluates an expression in the order its syntax tree gives, and
    so does numba's compiled code (no reassociation without fastmath): one
    instruction per operator of the tree computes what the compiled
    function computes, rounding for rounding.  Numbers are kept as Python
    numbers while an operator has only numbers (Python's own arithmetic, as
    in the compiled function's constants).
    """

    def __init__(self, args: list[str]) -> None:
        super().__init__({})
        self.args = args
        self.env: dict[str, int | float] = {}

    def reg(self, value) -> int:
        """A register holding ``value`` (a register already, or a number)."""
        return value if isinstance(value, _Reg) else self.const(float(value))

    def expr(self, node: ast.expr):
        if isinstance(node, ast.Constant) and type(node.value) in (int, float):
            return node.value
        if isinstance(node, ast.Name):
            if node.id not in self.env:
                raise TapeError(f"unknown name {node.id}")
            return self.env[node.id]
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            v = self.expr(node.operand)
            if isinstance(node.op, ast.UAdd):
                return v
            return _Reg(self.emit(NEG, v)) if isinstance(v, _Reg) else -v
        if isinstance(node, ast.BinOp) and type(node.op) in _FOLD:
            a, b = self.expr(node.left), self.expr(node.right)
            if not isinstance(a, _Reg) and not isinstance(b, _Reg):
                return _FOLD[type(node.op)](a, b)
            if isinstance(node.op, ast.Pow):
                if type(b) is int and b >= 1:
                    return a if b == 1 else _Reg(self.emit(POWI, a, b))
                return _Reg(self.emit(POWF, self.reg(a), self.reg(b)))
            return _Reg(self.emit(_BINOPS[type(node.op)], self.reg(a), self.reg(b)))
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                and node.value.id == "numpy" and node.attr in _NUMPY_CONSTS):
            return _NUMPY_CONSTS[node.attr]
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                and isinstance(node.func.value, ast.Name) and node.func.value.id == "numpy"
                and not node.keywords):
            name, args = node.func.attr, node.args
            if name == "sign" and len(args) == 1:
                arg = args[0]
                if isinstance(arg, ast.Attribute) and arg.attr == "real":
                    arg = arg.value  # SIGN takes the sign of the real part itself
                return _Reg(self.emit(SIGN, self.reg(self.expr(arg))))
            if name == "arctan2" and len(args) == 2:
                return _Reg(self.emit(ATAN2, self.reg(self.expr(args[0])),
                                      self.reg(self.expr(args[1]))))
            if name in _NUMPY_FUNCS and len(args) == 1:
                return _Reg(self.emit(_NUMPY_FUNCS[name], self.reg(self.expr(args[0]))))
        raise TapeError(f"no instruction for {ast.unparse(node)[:80]}")


class _Reg(int):
    """A register number (an int that is not a number of the expression)."""


def lower_source(fn: ast.FunctionDef, outputs: list[tuple[str, tuple[int, ...]]]) -> Tape:
    """The tape of one generated function of the numba dialect (:func:`codegen.generate`).

    Parameters
    ----------
    fn : ast.FunctionDef
        The function's syntax tree (``ast.parse`` of generated source: never
        executed, and only the node types the printer writes are accepted).
    outputs : list of (str, tuple of int)
        The function's outputs in order, by their names in the source (an
        array output ``name`` is the buffer ``out_name``) and shapes; they
        are stored one after the other into the output vector.

    Raises
    ------
    TapeError
        For anything the printer does not write.
    """
    args = [a.arg for a in fn.args.args]
    low = _SourceLowering(args)
    offset, shapes, k = {}, {}, 0
    for name, shape in outputs:
        offset[name], shapes[name] = k, shape
        k += int(np.prod(shape, dtype=int))
    inputs = {"x": LX, "u": LU, "p": LP}
    for stmt in fn.body:
        if isinstance(stmt, ast.Return):
            values = stmt.value.elts if isinstance(stmt.value, ast.Tuple) else [stmt.value]
            for v in values:
                if isinstance(v, ast.Name) and v.id in offset:
                    low.code.append((ST, offset[v.id], low.reg(low.expr(v)), 0))
            break
        if not (isinstance(stmt, ast.Assign) and len(stmt.targets) == 1):
            raise TapeError(f"no instruction for {ast.unparse(stmt)[:80]}")
        target, value = stmt.targets[0], stmt.value
        if isinstance(target, ast.Name):
            if (isinstance(value, ast.Subscript) and isinstance(value.value, ast.Name)
                    and value.value.id in inputs and isinstance(value.slice, ast.Constant)):
                low.env[target.id] = _Reg(low.emit(inputs[value.value.id], value.slice.value))
            elif isinstance(value, ast.Name) and value.id == "t":
                low.env[target.id] = _Reg(low.emit(LT))
            else:
                low.env[target.id] = low.expr(value)
            continue
        if not (isinstance(target, ast.Subscript) and isinstance(target.value, ast.Name)
                and target.value.id.startswith("out_") and target.value.id[4:] in offset):
            raise TapeError(f"no instruction for {ast.unparse(target)[:80]}")
        name = target.value.id[4:]
        index = target.slice.elts if isinstance(target.slice, ast.Tuple) else [target.slice]
        flat = int(np.ravel_multi_index([i.value for i in index], shapes[name]))
        v = low.expr(value)
        if not isinstance(v, _Reg) and v == 0:
            continue  # the interpreter zeroes the output vector first
        low.code.append((ST, offset[name] + flat, low.reg(v), 0))
    code = np.array(low.code, dtype=np.int32).reshape(-1, 4)
    return Tape(code=code, consts=np.array(low.consts, float), n_reg=max(low.n_reg, 1), n_out=k)


# ---------------------------------------------------------------------------
# The functions of a phase, as tapes.

#: Functions per phase, in the order of :class:`Program`'s table: ``rhs``
#: (f (n), L), ``vjp`` (∇_x, ∇_u, ∂_t of wᵀf + c L with (w, c) after p: (n),
#: (m), ()), ``point`` (Φ, res (r)), ``point_grad`` (Φ_x (n), Φ_u (m), Φ_t)
#: and ``reset`` (R (n), R_x (n, n), R_t (n)).
KINDS = ("rhs", "vjp", "point", "point_grad", "reset")


def _outputs(kind: str, n: int, m: int, r: int) -> list[tuple[str, tuple[int, ...]]]:
    """The outputs of one generated function (names as in its source) and their shapes."""
    return {"rhs": [("f", (n,)), ("L", ())],
            "vjp": [("vx", (n,)), ("vu", (m,)), ("vt", ())],
            "point": [("Phi", ()), ("res", (r,))],
            "point_grad": [("Phi_x", (n,)), ("Phi_u", (m,)), ("Phi_t", ())],
            "reset": [("R", (n,)), ("R_x", (n, n)), ("R_t", (n,))]}[kind]


#: Instructions whose ``b`` is a register (POWI's is an exponent, ST's ``dst`` an output index).
BINARY_OPS = frozenset((ADD, SUB, MUL, DIV, POWF, ATAN2))
_LOADS = frozenset((LX, LU, LP, LT, LC))


def resolve(tapes: list[Tape], n: int, m: int, n_p: int):
    """The tapes with their loads resolved to fixed registers.

    Registers are renumbered so that every constant of ``tapes`` (shared,
    each value once) and every input have a register of their own:
    constants from 0, then x (n), u (m), p (n_p, the longest parameter
    vector of any tape) and t, then each tape's temporaries.  The load
    instructions disappear: the interpreter's caller writes the constants
    once per sweep and :func:`~mpdopt_cli.backends.tape_vm.run` the inputs
    once per call, which on the examples removed a fifth of the
    instructions.

    Returns
    -------
    codes : list of ndarray, each (K_i, 4), int32
    consts : ndarray, float64
        The constants, register k holding consts[k].
    n_reg : int
    lay : ndarray, shape (4,), int64
        First register of x, u, p and t.
    """
    index: dict[float, int] = {}
    for tape in tapes:
        for c in tape.consts.tolist():
            index.setdefault(c, len(index))
    nc = len(index)
    lay = np.array([nc, nc + n, nc + n + m, nc + n + m + n_p], np.int64)
    fixed = nc + n + m + n_p + 1
    load_base = {LX: lay[0], LU: lay[1], LP: lay[2], LT: lay[3]}
    codes, n_reg = [], fixed
    for tape in tapes:
        alias: dict[int, int] = {}
        rows = []
        for op, d, a, b in tape.code.tolist():
            if op == LC:
                alias[d] = index[float(tape.consts[a])]
            elif op in load_base:
                alias[d] = int(load_base[op]) + (a if op != LT else 0)
            elif op == ST:
                rows.append((ST, d, alias.get(a, a + fixed), 0))
            elif op == POWI:
                rows.append((POWI, d + fixed, alias.get(a, a + fixed), b))
            elif op in BINARY_OPS:
                rows.append((op, d + fixed, alias.get(a, a + fixed), alias.get(b, b + fixed)))
            else:
                rows.append((op, d + fixed, alias.get(a, a + fixed), 0))
        codes.append(np.array(rows, np.int32).reshape(-1, 4))
        n_reg = max(n_reg, fixed + tape.n_reg)
    consts = np.array(sorted(index, key=index.get), float)
    return codes, consts, n_reg, lay


@dataclass
class Program:
    """Every function of every phase of a model in one instruction array.

    Attributes
    ----------
    code : ndarray, shape (K, 4), int32
        The resolved instructions (:func:`resolve`): no loads.
    consts : ndarray, float64
        Register k holds consts[k] (written once per sweep).
    table : ndarray, shape (P, len(KINDS), 2), int64
        [start, stop) of each function's instructions in ``code``; (0, 0)
        for a phase without a reset.
    n_reg : int
    has_reset : ndarray, shape (P,), bool
    lay : ndarray, shape (4,), int64
        First register of x, u, p and t.
    """

    code: np.ndarray
    consts: np.ndarray
    table: np.ndarray
    n_reg: int
    has_reset: np.ndarray
    lay: np.ndarray

    def to_json(self) -> dict:
        return {"code": self.code.ravel().tolist(), "consts": self.consts.tolist(),
                "table": self.table.ravel().tolist(), "n_reg": self.n_reg,
                "has_reset": self.has_reset.astype(int).tolist(), "lay": self.lay.tolist()}

    @classmethod
    def from_json(cls, data: dict, kinds: tuple[str, ...] = KINDS) -> "Program":
        has = np.array(data["has_reset"], bool)
        return cls(code=np.array(data["code"], np.int32).reshape(-1, 4),
                   consts=np.array(data["consts"], float),
                   table=np.array(data["table"], np.int64).reshape(len(has), len(kinds), 2),
                   n_reg=int(data["n_reg"]), has_reset=has,
                   lay=np.array(data["lay"], np.int64).reshape(4))


def assemble(phases: list[dict[str, Tape]], n: int, m: int, n_p: int,
             kinds: tuple[str, ...] = KINDS) -> Program:
    """Every phase's tapes in one program, loads resolved (:func:`resolve`).

    ``n_p``: the longest parameter vector of any tape (p and the vjp's
    weights); ``kinds``: the columns of the table (:data:`KINDS` or
    :data:`STAGE_KINDS`).
    """
    slots = [(i, j, tapes[kind]) for i, tapes in enumerate(phases)
             for j, kind in enumerate(kinds) if kind in tapes]
    codes, consts, n_reg, lay = resolve([t for _, _, t in slots], n, m, n_p)
    table = np.zeros((len(phases), len(kinds), 2), np.int64)
    start = 0
    for (i, j, _), c in zip(slots, codes):
        table[i, j] = (start, start + len(c))
        start += len(c)
    return Program(code=np.concatenate(codes) if codes else np.zeros((0, 4), np.int32),
                   consts=consts, table=table, n_reg=n_reg,
                   has_reset=np.array(["reset" in t for t in phases], bool), lay=lay)


def _functions(source: str) -> dict[str, ast.FunctionDef]:
    """The functions of generated source by name (parsed, never executed)."""
    return {node.name: node for node in ast.parse(source).body
            if isinstance(node, ast.FunctionDef)}


def model_program(compiled) -> Program:
    """The program of a compiled model, lowered once and cached under its key.

    Lowered from the numba dialect the compiled backend compiles (the
    model's functions and the stage adjoints ``vjp_{i}``), so the
    interpreter computes what the specialised kernels compute, rounding for
    rounding; phases that repeat an earlier phase's expressions
    (``compiled.bodies``) share its tapes.

    Raises
    ------
    TapeError
        For a function the tape cannot represent.
    """
    from .compile import adjoint_source

    digest = hashlib.sha256(Path(__file__).read_bytes()).hexdigest()[:12]
    name = f"tape_{compiled.key}_{digest}.json"
    cached = read_json(name)
    if cached is not None:
        try:
            return Program.from_json(cached)
        except (KeyError, TypeError, ValueError):
            pass  # an unreadable document: lowered again and replaced
    model = compiled.symbolic
    n, m = model.n, model.m
    fns = _functions(compiled.sources["numba"])
    fns.update(_functions(adjoint_source(compiled)))
    bodies = compiled.bodies or list(range(len(model.phases)))
    tapes: list[dict[str, Tape]] = []
    for i, ph in enumerate(model.phases):
        if bodies[i] != i:
            tapes.append(tapes[bodies[i]])
            continue
        kinds = KINDS if ph.reset is not None else KINDS[:-1]
        tapes.append({k: lower_source(fns[f"{k}_{i}"], _outputs(k, n, m, len(ph.residual)))
                      for k in kinds})
    program = assemble(tapes, n, m, len(model.p) + n + 1)
    write_json(name, program.to_json())
    return program


# ---------------------------------------------------------------------------
# The functions of the ddp method's stage kernels, as tapes.

#: Functions per phase of a stagewise program, in the order of its table:
#: ``rhs``, ``point``, ``point_grad``, ``reset`` as in :data:`KINDS`; ``jac``
#: (f_x (n, n), f_u (n, m), f_t (n), L_x (n), L_u (m), L_t); the second
#: derivatives ``hess`` (of wᵀf + c L, (w, c) after p), ``point_hess`` and
#: ``reset_hess`` (of wᵀR, w after p), each on its active block of
#: q = (x, u, t), row-major (:func:`~mpdopt_cli.symbolic.compile.second_order_source`).
STAGE_KINDS = ("rhs", "jac", "point", "point_grad", "hess", "point_hess", "reset", "reset_hess")
#: The Hessian kinds of :data:`STAGE_KINDS`, in the order of :class:`StageProgram`'s ``act``.
HESSIANS = ("hess", "point_hess", "reset_hess")


@dataclass
class StageProgram:
    """The tapes of the stage kernels of every phase, with the Hessians' blocks.

    Attributes
    ----------
    program : Program
        Its table's columns are :data:`STAGE_KINDS`.
    act : ndarray, shape (P, 3, n + m + 1), int64
        Per phase and Hessian (:data:`HESSIANS`), the indices into
        q = (x, u, t) of its active block (the first ``nact`` entries).
    nact : ndarray, shape (P, 3), int64
    """

    program: Program
    act: np.ndarray
    nact: np.ndarray


def _stage_outputs(kind: str, n: int, m: int, r: int, n_aug: int) -> list[tuple[str, tuple]]:
    if kind == "jac":
        return [("f_x", (n, n)), ("f_u", (n, m)), ("f_t", (n,)), ("L_x", (n,)), ("L_u", (m,)),
                ("L_t", ())]
    if kind in HESSIANS:
        return [("H", (n_aug, n_aug))]
    return _outputs(kind, n, m, r)


def stage_program(compiled) -> StageProgram:
    """The stage kernels' functions of a compiled model as tapes, cached under its key.

    Lowered, like :func:`model_program`, from the numba dialect that
    :mod:`~mpdopt_cli.ddp.kernels` compiles (the model's
    functions and :func:`~mpdopt_cli.symbolic.compile.second_order_source`),
    so the interpreted stage kernels round as the specialised ones do.

    Raises
    ------
    TapeError
        For a function the tape cannot represent.
    """
    from .compile import second_order_source

    digest = hashlib.sha256(Path(__file__).read_bytes()).hexdigest()[:12]
    name = f"tape_stage_{compiled.key}_{digest}.json"
    model = compiled.symbolic
    n, m, P = model.n, model.m, len(model.phases)
    cached = read_json(name)
    if cached is not None:
        try:
            return StageProgram(Program.from_json(cached["program"], STAGE_KINDS),
                                np.array(cached["act"], np.int64).reshape(P, 3, n + m + 1),
                                np.array(cached["nact"], np.int64).reshape(P, 3))
        except (KeyError, TypeError, ValueError):
            pass  # an unreadable document: lowered again and replaced
    second, active = second_order_source(compiled)
    fns = _functions(compiled.sources["numba"])
    fns.update(_functions(second))
    bodies = compiled.bodies or list(range(P))
    act = np.zeros((P, 3, n + m + 1), np.int64)
    nact = np.zeros((P, 3), np.int64)
    tapes: list[dict[str, Tape]] = []
    for i, ph in enumerate(model.phases):
        own: dict[str, Tape] = {}
        for kind in STAGE_KINDS:
            fname = f"{kind}_{i}"
            if kind in HESSIANS:
                if fname not in active:
                    continue  # no reset, or phase 0's (never applied)
                block = active[fname]
                h = HESSIANS.index(kind)
                act[i, h, :len(block)] = block
                nact[i, h] = len(block)
            elif kind == "reset" and ph.reset is None:
                continue
            if fname in fns:
                own[kind] = lower_source(fns[fname], _stage_outputs(
                    kind, n, m, len(ph.residual), len(active.get(fname, ()))))
            else:  # an alias of the body's function (the same expressions)
                own[kind] = tapes[bodies[i]][kind]
        tapes.append(own)
    program = StageProgram(assemble(tapes, n, m, len(model.p) + n + 1, STAGE_KINDS), act, nact)
    write_json(name, {"program": program.program.to_json(), "act": program.act.ravel().tolist(),
                      "nact": program.nact.ravel().tolist()})
    return program
