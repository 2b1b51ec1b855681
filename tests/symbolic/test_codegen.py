"""The generated source against sympy's own lambdify, on random points.

:func:`~mpdopt_cli.symbolic.codegen.generate` prints sympy trees as Python in
two dialects; both are run here as plain Python (the numba dialect is
numba-compatible Python, so no compile is needed to check its values) and
compared with ``sympy.lambdify`` of the same expressions, which shares
nothing with the generator but sympy's numpy printer.  The complex-step
checks compare with sympy's derivative.
"""

from __future__ import annotations

import numpy as np
import pytest
import sympy as sp

from mpdopt_cli.symbolic.codegen import (NUMPY_PRELUDE, Output, as_expr, compile_source,
                                         generate, source_hash)
from mpdopt_cli.symbolic.functions import RealAbs

# A user may name a state like a generated name or a module: x_1, numpy, t_.
X = [sp.Symbol("x_1", real=True), sp.Symbol("numpy", real=True), sp.Symbol("q", real=True)]
U = [sp.Symbol("u", real=True)]
P = [sp.Symbol("k", real=True), sp.Symbol("t_", real=True)]
T = sp.Symbol("t", real=True)
x1, npy, q = X
(u,) = U
k, tp = P

#: Every form the printer treats apart: integer powers written as products
#: (2..8), negative and large powers, a fractional power, the functions, the
#: real |.|, and a shared subexpression (sin(x1 * q)) for cse.
F = sp.Matrix([x1 ** 3 - npy ** -2 + q ** 9 * k,
               sp.sin(x1 * q) * sp.exp(-T ** 2),
               sp.atan2(npy, 1 + x1 ** 2) + sp.sqrt(1 + q ** 2)
               + RealAbs(u - tp) * sp.sin(x1 * q)])
L = (sp.cos(u) * x1 ** 2 + sp.log(2 + npy ** 2)
     + sp.Rational(1, 3) * (1 + q ** 2) ** sp.Rational(3, 2))
OUTPUTS = [Output("f", F), Output("L", L),
           Output("f_x", F.jacobian(sp.Matrix(X)), matrix=True),
           Output("f_u", F.jacobian(sp.Matrix(U)), matrix=True)]


def reference(points):
    """f, L, f_x, f_u at each point by sympy's lambdify (no mpdopt code)."""
    args = X + U + P + [T]
    funcs = [sp.lambdify(args, o.value.subs(RealAbs(u - tp), sp.Abs(u - tp)), "numpy")
             for o in OUTPUTS]
    return [[np.asarray(f(*xv, *uv, *pv, tv), float).reshape(o.shape)
             for f, o in zip(funcs, OUTPUTS)] for xv, uv, pv, tv in points]


@pytest.fixture(scope="module")
def points():
    rng = np.random.default_rng(13)
    return [(rng.uniform(-2, 2, 3), rng.uniform(-2, 2, 1), rng.uniform(-1, 1, 2),
             float(rng.uniform(0, 3))) for _ in range(6)]


def test_numpy_dialect_matches_lambdify_over_a_batch(points):
    source = generate("fn", OUTPUTS, X, U, P, T, "numpy")
    fn = compile_source(source, NUMPY_PRELUDE, "fn")["fn"]
    xs = np.array([pt[0] for pt in points])
    us = np.array([pt[1] for pt in points])
    p = points[0][2]  # parameters are shared by the batch
    ts = np.array([pt[3] for pt in points])
    got = fn(xs, us, p, ts)
    want = reference([(xv, uv, p, tv) for xv, uv, _, tv in points])
    for j, o in enumerate(OUTPUTS):
        assert got[j].shape == (len(points),) + o.shape
        for b in range(len(points)):
            np.testing.assert_allclose(got[j][b], want[b][j], rtol=1e-13, atol=1e-13)


def test_numba_dialect_runs_as_python_and_matches_lambdify(points):
    source = generate("fn", OUTPUTS, X, U, P, T, "numba")
    namespace = {"numpy": np}
    exec(compile(source, "<generated>", "exec"), namespace)  # safe: printed from sympy trees
    fn = namespace["fn"]
    for (xv, uv, pv, tv), want in zip(points, reference(points)):
        buffers = {o.name: np.full(o.shape, np.nan) for o in OUTPUTS if o.shape}
        scalar = fn(xv, uv, pv, tv, *buffers.values())
        for j, o in enumerate(OUTPUTS):
            value = buffers[o.name] if o.shape else scalar
            np.testing.assert_allclose(value, want[j], rtol=1e-13, atol=1e-13)


def test_a_complex_step_through_powers_and_abs_gives_sympys_derivative():
    # x**3 on a negative base and |x| are where a printed pow or abs would
    # spoil the imaginary part of a complex step.
    xs = sp.Symbol("xs", real=True)
    e = xs ** 3 + RealAbs(xs) + xs ** -2
    fn = compile_source(generate("g", [Output("e", e)], [xs], [], [], T, "numpy"),
                        NUMPY_PRELUDE, "g")["g"]
    eps = 1e-30
    for x0 in (-1.7, -0.3, 0.8):
        (value,) = fn(np.array([[x0 + 1j * eps]]), np.zeros((1, 0)), np.zeros(0), 0.0)
        exact = float(sp.diff(e, xs).subs(xs, x0))  # 3 x² + sign(x) - 2 x⁻³
        assert value[0].imag / eps == pytest.approx(exact, rel=1e-14)


def test_unused_inputs_are_not_read_and_zero_entries_stay_zero():
    y = sp.Symbol("y", real=True)
    out = [Output("v", sp.Matrix([0, y ** 2]))]
    source = generate("h", out, [y, sp.Symbol("z", real=True)], U, P, T, "numpy")
    assert "x_1 =" not in source and "u_0 =" not in source  # z and u never used
    (v,) = compile_source(source, NUMPY_PRELUDE, "h")["h"](
        np.array([[3.0, 9.0]]), np.zeros((1, 1)), np.zeros(2), 0.0)
    assert v.tolist() == [[0.0, 9.0]]


def test_the_source_hash_is_stable_and_separates_its_parts():
    assert source_hash("a", "b") == source_hash("a", "b")
    assert len({source_hash("ab", "c"), source_hash("a", "bc"), source_hash("abc"),
                source_hash("c", "ab")}) == 4


def test_a_string_is_never_turned_into_an_expression():
    with pytest.raises(TypeError, match="parse_expression"):
        as_expr("__import__('os')")
    assert as_expr(2) == sp.Integer(2)
