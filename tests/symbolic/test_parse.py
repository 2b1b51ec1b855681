"""The whitelisted expression parser: trees, names, refusals, guards, fuzzing."""

from __future__ import annotations

import math
import random
import time

import pytest
import sympy as sp

from mpdopt_cli.errors import ProblemError
from mpdopt_cli.choices import RESERVED_NAMES
from mpdopt_cli.symbolic.functions import CONSTANTS, FUNCTIONS, RealAbs
from mpdopt_cli.symbolic.parse import MAX_DEPTH, MAX_LENGTH, free_names, parse_expression

x, y, theta, t = sp.symbols("x y theta t", real=True)
NAMES = {"x": x, "y": y, "theta": theta}


def parse(text, names=NAMES, **kw):
    return parse_expression(text, names, **kw)


# -- correct trees ------------------------------------------------------------

@pytest.mark.parametrize("text, expected", [
    ("-x**2 + atan2(y, x) * E", -x**2 + sp.atan2(y, x) * sp.E),
    ("-2**2", sp.Integer(-4)),                 # ** binds tighter than unary minus
    ("2**-1", sp.Rational(1, 2)),
    ("2**3**2", sp.Integer(512)),              # ** is right-associative
    ("(2**3)**2", sp.Integer(64)),
    ("x - y - x", -y),                         # left-associative: not x - (y - x)
    ("x / y / x", 1 / y),
    ("x * y / x * 2", 2 * y),
    ("1/3", sp.Rational(1, 3)),
    ("5*pi/9", 5 * sp.pi / 9),
    ("+x", x),
    ("--x", x),
    ("-(x + y)", -x - y),
    ("sqrt(4)", sp.Integer(2)),
    ("abs(x) + exp(y) * log(theta)", RealAbs(x) + sp.exp(y) * sp.log(theta)),
    ("sin(theta)**2 + cos(theta)**2", sp.sin(theta)**2 + sp.cos(theta)**2),
    ("  x + 1  ", x + 1),
    ("x  # a comment", x),
    ("(x +\n y)", x + y),                      # a newline inside parentheses
    ("1_000 * x", 1000 * x),
    ("E**x", sp.exp(x)),
    ("pi", sp.pi),
])
def test_trees_match_sympy_built_by_hand(text, expected):
    result = parse(text)
    assert sp.simplify(result - expected) == 0
    assert result == expected  # and structurally the same tree


def test_exact_numbers_stay_exact():
    value = parse("5*pi/9")
    assert not value.has(sp.Float)
    assert value == sp.Rational(5, 9) * sp.pi
    third = parse("1/3")
    assert isinstance(third, sp.Rational) and third.q == 3


def test_decimal_literal_is_the_double():
    value = parse("1e-3")
    assert isinstance(value, sp.Float)
    assert float(value) == 0.001                 # bit-for-bit the double
    assert float(parse("0.1")) == 0.1


@pytest.mark.parametrize("name", [n for n, (_, arity) in FUNCTIONS.items() if arity == 1])
def test_each_function_matches_math(name):
    # Independent reference: Python's math module at a point inside every domain.
    reference = {"abs": abs}.get(name) or getattr(math, name)
    arg = -0.3 if name == "abs" else 0.3
    value = float(parse(f"{name}({arg})"))
    assert value == pytest.approx(reference(arg), rel=1e-14, abs=0)


def test_atan2_argument_order_is_pythons():
    value = float(parse("atan2(0.3, -0.5)"))
    assert value == pytest.approx(math.atan2(0.3, -0.5), rel=1e-14)
    assert parse("atan2(y, x)") == sp.atan2(y, x)


def test_vocabulary_tables():
    assert set(FUNCTIONS) == {"sin", "cos", "tan", "asin", "acos", "atan", "atan2",
                              "sinh", "cosh", "tanh", "exp", "log", "sqrt", "abs"}
    assert FUNCTIONS["atan2"][1] == 2
    assert CONSTANTS == {"pi": sp.pi, "E": sp.E}
    assert RESERVED_NAMES == set(FUNCTIONS) | {"pi", "E", "t"}


# -- numbers given directly ----------------------------------------------------

def test_plain_numbers_are_accepted():
    assert parse_expression(3, {}) == 3 and isinstance(parse_expression(3, {}), sp.Integer)
    half = parse_expression(0.5, {})
    assert isinstance(half, sp.Float) and float(half) == 0.5
    assert parse_expression(-2, {}) == -2


@pytest.mark.parametrize("value, match", [
    (True, "boolean"),
    (False, "boolean"),
    (float("inf"), "not finite"),
    (float("nan"), "not finite"),
    (10**400, "out of the range"),
    (None, "expected an expression"),
    ([1, 2], "expected an expression"),
])
def test_bad_plain_values(value, match):
    with pytest.raises(ProblemError, match=match):
        parse_expression(value, {})


# -- names ----------------------------------------------------------------------

def test_parameters_are_substituted_through_names():
    params = {"Mp": sp.Float(1.0), "L": sp.Float(0.15)}
    inertia = parse("Mp*L**2/3", params)
    names = {**params, "I": inertia, "theta": theta}
    expr = parse("I/L * theta", names)
    assert free_names(expr) == {"theta"}
    assert float(expr.subs(theta, 2.0)) == pytest.approx(2 * 0.15 / 3, rel=1e-15)


def test_python_numbers_in_names_are_accepted():
    expr = parse("k*x + c", {"k": 2, "c": 0.5, "x": x})
    assert expr == 2 * x + sp.Float(0.5)


def test_t_only_when_the_caller_allows_it():
    with pytest.raises(ProblemError, match="unknown name 't'"):
        parse("sin(t)")
    assert parse("sin(t)", {**NAMES, "t": t}) == sp.sin(t)


def test_free_names():
    expr = parse("sin(theta)*t + L", {"theta": theta, "t": t, "L": sp.Float(2.0)})
    assert free_names(expr) == {"theta", "t"}
    assert free_names(sp.Integer(1)) == set()


@pytest.mark.parametrize("text, suggestion", [
    ("thetta + 1", "unknown name 'thetta' (did you mean 'theta'?)"),
    ("sinn(x)", "unknown function 'sinn' (did you mean 'sin'?)"),
    ("pii * x", "did you mean 'pi'?"),
    ("cos(thta)", "did you mean 'theta'?"),
])
def test_did_you_mean(text, suggestion):
    with pytest.raises(ProblemError) as info:
        parse(text)
    assert suggestion in str(info.value)


def test_unknown_name_without_a_close_match_lists_what_is_allowed():
    with pytest.raises(ProblemError) as info:
        parse("zzzqqq")
    message = str(info.value)
    assert "unknown name 'zzzqqq'" in message
    assert "did you mean" not in message
    for allowed in ("x", "theta", "pi", "atan2"):
        assert allowed in message


def test_file_and_path_in_the_message():
    with pytest.raises(ProblemError) as info:
        parse("dtheta + thetta", file="rover.toml", path="phases[1].dynamics.dphi")
    err = info.value
    assert err.file == "rover.toml" and err.path == "phases[1].dynamics.dphi"
    assert str(err).startswith("rover.toml: `phases[1].dynamics.dphi`: unknown name")


def test_syntax_error_shows_the_expression_and_a_caret():
    with pytest.raises(ProblemError) as info:
        parse("x +* y", file="p.toml", path="cost.running")
    lines = str(info.value).splitlines()
    assert "syntax error" in lines[0]
    shown, caret = lines[1], lines[2]
    assert shown.strip() == "x +* y"
    assert caret.strip() == "^"
    assert shown[caret.index("^")] == "*"


# -- refusals ----------------------------------------------------------------------

@pytest.mark.parametrize("text, match", [
    ("", "empty expression"),
    ("   ", "empty expression"),
    ("x +", "syntax error"),
    ("x y", "syntax error"),
    ("x.y", "attribute access is not allowed"),
    ("().__class__", "attribute access is not allowed"),
    ("x[0]", "subscripts"),
    ("lambda: 1", "lambda expressions are not allowed"),
    ("[z for z in y]", "comprehensions are not allowed"),
    ("sum(z for z in y)", "unknown function 'sum'"),
    ("(z for z in y)", "comprehensions"),
    ("{z: 1 for z in y}", "comprehensions"),
    ("'a'", "strings are not allowed"),
    ("b'a'", "bytes are not allowed"),
    ("f'{x}'", "f-strings are not allowed"),
    ("x < y", "comparisons are not allowed"),
    ("x == y", "comparisons are not allowed"),
    ("x and y", "boolean operators"),
    ("not x", "boolean operator 'not'"),
    ("x if y else 1", "conditional expressions"),
    ("(z := 1)", "assignment expressions"),
    ("x // y", "floor division"),
    ("x % y", "modulo"),
    ("x @ y", "matrix multiplication"),
    ("x ^ 2", r"bitwise operator '\^'.*\*\*"),
    ("x | y", "bitwise"),
    ("x & y", "bitwise"),
    ("x << 1", "bitwise"),
    ("~x", "bitwise"),
    ("(x, y)", "tuples are not allowed"),
    ("[x, y]", "lists are not allowed"),
    ("{x: y}", "dictionaries are not allowed"),
    ("{x}", "sets are not allowed"),
    ("True", "booleans"),
    ("None", "'None' is not allowed"),
    ("1j", "complex numbers are not allowed"),
    ("__import__('os').system('ls')", "only the functions"),
    ("open('f')", "unknown function 'open'"),
    ("x(1)", "'x' is not a function"),
    ("pi(1)", "'pi' is not a function"),
    ("sin", "'sin' is a function"),
    ("sin(x, y)", r"sin\(\) takes 1 argument, got 2"),
    ("atan2(x)", r"atan2\(\) takes 2 arguments, got 1"),
    ("sin(x=1)", "keyword arguments are not allowed"),
    ("sin(**x)", "'\\*\\*' arguments are not allowed"),
    ("sin(*x)", "starred arguments"),
    ("(yield x)", "'yield' is not allowed"),
    ("x\0", "null"),
])
def test_refusals_name_the_construct(text, match):
    with pytest.raises(ProblemError, match=match):
        parse(text)


def test_refusal_quotes_the_offending_part():
    with pytest.raises(ProblemError, match="attribute access is not allowed: 'x.real'"):
        parse("1 + x.real")


@pytest.mark.parametrize("text", ["1/0", "x/0", "x/0.0", "x/(y - y)", "0**-1", "log(0)",
                                  "x + tan(pi/2)", "atan2(0, 0)"])
def test_division_by_zero(text):
    with pytest.raises(ProblemError, match="division by zero"):
        parse(text)


@pytest.mark.parametrize("text", ["sqrt(-1)", "log(-1)", "asin(2)", "(-8)**(1/3)", "x + sqrt(-2.0)",
                                  "(-0.5)**tanh(2)"])
def test_constant_that_is_not_real(text):
    with pytest.raises(ProblemError, match="not a real number"):
        parse(text)


# -- guards ---------------------------------------------------------------------------

@pytest.mark.parametrize("text, match", [
    ("9**9**9", "exponent is too large"),
    ("10**100000", "exponent is too large"),
    ("10**400", "too large"),
    ("2**1024", "too large"),
    ("10.0**309", "too large"),
    ("1e400", "out of the range of a double"),
    ("1" + "0" * 400, "401-digit number is out of the range"),
    ("10**300 * 10**300", "out of the range"),
    ("((2*x)**999)**999", "too large"),
    ("(((x*3)**100)**3)**3", "too large"),
    ("(x + 1)**2000", "exponent is too large"),
    ("(sqrt(2)*x)**1e300", "exponent is too large"),
    ("exp(1000)", "constant is out of the range of a double"),
    ("x * exp(exp(exp(100)))", r"out of the range of a double .*: 'exp\(exp\(100\)\)'"),
    ("pi**1000", "constant is out of the range"),
    ("exp(700)**1000", "constant is out of the range"),
    ("sinh(800) * x", "constant is out of the range"),
])
def test_work_explosions_are_refused_quickly(text, match):
    start = time.perf_counter()
    with pytest.raises(ProblemError, match=match):
        parse(text)
    assert time.perf_counter() - start < 2.0


@pytest.mark.parametrize("text, expected", [
    ("2**1000", sp.Integer(2)**1000),          # large but within a double
    ("1**100000", sp.Integer(1)),
    ("(-1)**100001", sp.Integer(-1)),
    ("x**5000", x**5000),                      # a plain name may take any exponent
    ("0.5**1000", sp.Float(0.5)**1000),
    ("exp(700) * x", sp.exp(700) * x),         # about 1e304: still a double
])
def test_large_but_harmless_powers_are_kept(text, expected):
    assert parse(text) == expected


def test_length_limit():
    text = "x+" * (MAX_LENGTH // 2) + "x"
    with pytest.raises(ProblemError, match=f"too long .*at most {MAX_LENGTH}"):
        parse(text)


def test_depth_limit():
    ok = "sin(" * (MAX_DEPTH - 1) + "x" + ")" * (MAX_DEPTH - 1)
    assert parse(ok).has(sp.sin)
    with pytest.raises(ProblemError, match="nested too deeply"):
        parse("sin(" * MAX_DEPTH + "x" + ")" * MAX_DEPTH)
    with pytest.raises(ProblemError, match="nested too deeply"):
        parse("-" * 150 + "x")
    with pytest.raises(ProblemError, match="nested too deeply"):
        parse("x**" * 120 + "x")


def test_long_flat_sums_and_products_cost_no_depth():
    # 400 operands: four times MAX_DEPTH, within MAX_NODES
    assert parse(" + ".join(["x"] * 400)) == 400 * x
    assert parse(" * ".join(["x"] * 400)) == x**400
    assert parse(" - ".join(["x"] * 399)) == -397 * x


# -- fuzzing: nothing but a sympy expression or a ProblemError ---------------------

_SNIPPETS = [
    "__import__('os').system('ls')", "().__class__", "lambda: 1", "[x for x in y]",
    "open('f')", "x.y", "x[0]", '"a"', "x**", "**x", "sin(", ")", "(x", "1e", "1e-3",
    "9**9**9", "1/0", "x if y else 0", "x=1", "import os", "exec('1')", "eval", "\\",
    "#", "\n", "\t", "@", "$", "`", "?", "!", ";", ":", "...", "atan2(x, y)", "theta",
]
_TOKENS = ["x", "y", "theta", "t", "1", "0", "2.5", "1e3", "pi", "E", "sin", "atan2",
           "sqrt", "(", ")", ",", "+", "-", "*", "/", "**", "//", "%", ".", "[", "]",
           "'", '"', "=", "<", "lambda", "for", "in", " ", "_", "__class__", "j", ":"]


def _random_expression(rng: random.Random, depth: int = 0) -> str:
    """A well-formed expression of the language (to mutate, or to accept)."""
    if depth > 3 or rng.random() < 0.3:
        return rng.choice(["x", "y", "theta", "t", "2", "0.5", "1e-3", "pi", "E", "3"])
    kind = rng.randrange(4)
    if kind == 0:
        op = rng.choice(["+", "-", "*", "/", "**"])
        return f"({_random_expression(rng, depth + 1)}) {op} {_random_expression(rng, depth + 1)}"
    if kind == 1:
        return "-" + _random_expression(rng, depth + 1)
    if kind == 2:
        return f"atan2({_random_expression(rng, depth + 1)}, {_random_expression(rng, depth + 1)})"
    name = rng.choice([n for n, (_, arity) in FUNCTIONS.items() if arity == 1])
    return f"{name}({_random_expression(rng, depth + 1)})"


def _random_strings(seed: int, count: int):
    rng = random.Random(seed)
    alphabet = "xy01e.+-*/()[]{},'\"_:=<>%^~&|@!# \nsinpE"
    for snippet in _SNIPPETS:
        yield snippet
    for _ in range(count):
        kind = rng.random()
        if kind < 0.25:
            yield "".join(rng.choice(alphabet) for _ in range(rng.randint(0, 15)))
        elif kind < 0.5:
            text = _random_expression(rng)
            if rng.random() < 0.5:  # one character replaced
                i = rng.randrange(len(text))
                text = text[:i] + rng.choice(alphabet) + text[i + 1:]
            yield text
        elif kind < 0.8:
            yield "".join(rng.choice(_TOKENS) for _ in range(rng.randint(1, 12)))
        else:
            a, b = rng.choice(_SNIPPETS), rng.choice(_TOKENS)
            yield rng.choice([a + b, b + a, f"{b}({a})", f"({a}){b}"])


def test_fuzz_only_expressions_or_problem_errors():
    accepted = refused = 0
    for text in _random_strings(seed=20240601, count=600):
        try:
            result = parse(text, {**NAMES, "t": t})
        except ProblemError as err:
            assert err.message  # a real message, never empty
            refused += 1
        else:
            assert isinstance(result, sp.Expr), text
            assert free_names(result) <= {"x", "y", "theta", "t"}, text
            accepted += 1
    # The generator must exercise both outcomes, or the test proves little.
    assert accepted > 50 and refused > 200
