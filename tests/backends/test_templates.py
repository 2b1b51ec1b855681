"""The generated kernels' templates, their renderer and RK4's tableau.

Nothing here compiles with numba: the templates are checked as Python
source (each parses as it stands; rendered for two sizes it compiles and
names nothing undefined, the check pyflakes makes, done with ``ast``), and
the rendered RK4 step is run as plain Python (``njit`` the identity) against
RK4's stability polynomial, an independent reference.  The tableau is held
to the order conditions of a fourth-order method (Butcher 2016, §31).
"""

from __future__ import annotations

import ast
import builtins
import inspect
import math
import re
from fractions import Fraction

import numpy as np
import pytest

from tests.backends import reference_kernels
from mpdopt_cli.backends import numba_backend
from mpdopt_cli.ddp import kernels as numba_stagewise
from mpdopt_cli.ddp import riccati
from mpdopt_cli.ddp import stage_templates as stage_kernels
from mpdopt_cli.backends.tableau import RK4, ButcherTableau, stage_select
from mpdopt_cli.backends.templates import render
from mpdopt_cli.spec import problem_from_dict
from mpdopt_cli.symbolic.compile import compile_model
from mpdopt_cli.symbolic.model import build_model

#: Every template and the sizes it takes as literals.
TEMPLATES = {
    "_KERNELS": numba_backend._KERNELS, "_BACKWARD_WS": numba_backend._BACKWARD_WS,
    "REFERENCE": reference_kernels.REFERENCE, "REAL": stage_kernels.REAL,
    "CONGRUENCE": stage_kernels.CONGRUENCE, "RESET": stage_kernels.RESET,
}

#: The two sizes each template is rendered for: (n, m, n_dur).
SIZES = [(1, 0, 0), (3, 2, 2)]

_BUILTINS = set(dir(builtins))


def undefined_names(source: str, extern: set[str] = frozenset()) -> set[str]:
    """Names ``source`` reads that nothing defines (pyflakes' undefined-name check).

    Defined: the module's functions, assignments and imports, each
    function's arguments and the names it assigns, the builtins and
    ``extern`` (what the rest of a generated module provides).
    """
    tree = ast.parse(source)
    module = set(extern) | _BUILTINS
    for node in tree.body:
        if isinstance(node, ast.FunctionDef):
            module.add(node.name)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            module |= {(a.asname or a.name).split(".")[0] for a in node.names}
        elif isinstance(node, ast.Assign):
            module |= {t.id for t in node.targets if isinstance(t, ast.Name)}
    missing = set()
    for node in tree.body:
        scope = set(module)
        if isinstance(node, ast.FunctionDef):
            scope |= {a.arg for a in node.args.args + node.args.kwonlyargs}
            scope |= {n.id for n in ast.walk(node)
                      if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store)}
        missing |= {n.id for n in ast.walk(node)
                    if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Load) and n.id not in scope}
    return missing


def redefined(source: str) -> list[str]:
    """Functions defined twice in ``source`` (the second hides the first)."""
    names = [n.name for n in ast.parse(source).body if isinstance(n, ast.FunctionDef)]
    return sorted({n for n in names if names.count(n) > 1})


def _rendered(n: int, m: int, n_dur: int) -> dict[str, str]:
    """Each template rendered for body 1 (phase 1 for the reset) at these sizes."""
    return {"_KERNELS": numba_backend.kernels_source(1, n, m),
            "REFERENCE": reference_kernels.reference_source(1, n, m, n_dur),
            "REAL": stage_kernels.real_source(1, n, m, n_dur),
            "CONGRUENCE": stage_kernels.congruence_source("hess_1", 2, n + n_dur + m),
            "RESET": stage_kernels.reset_source(1, n, m, n_dur),
            "riccati": render(inspect.getsource(riccati.riccati.py_func), {"n": n, "m": m})}


#: What the rest of a generated module gives the rendered templates.
_EXTERN = {"np", "math", "njit", "ACT_HESS_1", "ACT_POINT_HESS_1", "ACT_RESET_HESS_1",
           *(f"{f}_1" for f in ("rhs", "vjp", "jac", "forward", "backward_ws", "point_grad",
                                 "hess", "point_hess", "reset", "reset_hess", "_congruence_hess",
                                 "_congruence_point_hess", "_congruence_reset_hess")),
           "_cholesky", "_cholesky_solve"}


@pytest.mark.parametrize("name", sorted(TEMPLATES))
def test_each_template_is_valid_python_as_it_stands(name):
    ast.parse(TEMPLATES[name])
    assert re.search(r"__[A-Z][A-Z0-9]*__", TEMPLATES[name])  # it has placeholders


@pytest.mark.parametrize("n, m, n_dur", SIZES)
def test_rendered_templates_compile_and_name_nothing_undefined(n, m, n_dur):
    for name, source in _rendered(n, m, n_dur).items():
        compile(source, f"<{name}>", "exec")
        assert not re.search(r"__[A-Z][A-Z0-9]*__", source), name  # every placeholder filled
        assert undefined_names(source, _EXTERN) == set(), name
        assert redefined(source) == [], name


@pytest.mark.parametrize("n, m, n_dur", SIZES)
def test_sizes_are_literals_of_the_rendered_source(n, m, n_dur):
    src = _rendered(n, m, n_dur)
    assert f"\n    n = {n}\n    m = {m}\n    n_dur = {n_dur}  # a literal" in src["REAL"]
    assert f"\n    n = {n}\n    m = {m}\n    n_dur = {n_dur}\n" in src["RESET"]
    assert f"\n    n_aug = 2\n    nv = {n + n_dur + m}\n" in src["CONGRUENCE"]
    assert f"\n    n = {n}\n    m = {m}\n" in src["riccati"]
    for name in ("_KERNELS", "REAL", "REFERENCE", "RESET"):
        # no size is read from an array any more (the literals are the only definitions)
        assert not re.search(r"\b(n|m|n_dur) = \w+\.shape", src[name]), name


#: A 1-state model without controls (its duration the decision), and a 3-state, 2-input one in two
#: phases, the second starting at a reset (every template in its modules).
SMALL = {"name": "small", "states": ["x"], "controls": [], "parameters": {"a": 0.7},
         "initial": {"x": 1.0},
         "phases": [{"duration": 1.0, "steps": 3, "dynamics": {"x": "-a*x + sin(t)"},
                     "optimize_duration": True, "duration_bounds": [0.5, 2.0],
                     "cost": {"running": "x**2"}}]}
DYN = {"x": "v", "v": "u1 - sin(x)*w", "w": "u2*v - 0.1*w**3"}
LARGE = {"name": "large", "states": ["x", "v", "w"], "controls": ["u1", "u2"],
         "initial": {"x": 0.1, "v": 0.0, "w": 0.3},
         "phases": [{"duration": 0.5, "steps": 3, "dynamics": DYN, "optimize_duration": True,
                     "duration_bounds": [0.1, 2.0],
                     "cost": {"Qu": 0.1, "running": "x**2*v", "terminal": "w*x"}},
                    {"duration": 0.5, "steps": 3, "dynamics": DYN,
                     "reset": {"v": "-0.5*v + x*w"},
                     "cost": {"Qu": 0.2, "terminal": "(x - 1)**2 + v*w"}}]}


@pytest.mark.parametrize("data", [SMALL, LARGE], ids=["n1-m0", "n3-m2-reset"])
def test_generated_modules_compile_and_name_nothing_undefined(data):
    compiled = compile_model(build_model(problem_from_dict(data, file="t.toml")))
    sweep = numba_backend.module_source(compiled)
    compile(sweep, "<sweep>", "exec")
    assert undefined_names(sweep) == set()
    assert redefined(sweep) == []
    for n_dur in sorted({0, len(compiled.phases)}):
        stage = numba_stagewise.module_source(compiled, "mpdopt_gen_x", n_dur)
        compile(stage, "<stagewise>", "exec")
        assert undefined_names(stage) == set()
        assert redefined(stage) == []
        ref = reference_kernels.module_source(compiled, "mpdopt_ddp_x", n_dur)
        compile(ref, "<reference>", "exec")
        assert undefined_names(ref) == set()
    if data is LARGE:
        assert "def reset_compose_1(" in stage


def _run_forward(n: int = 2, N: int = 5, h: float = 0.1):
    """The rendered forward kernels run as Python on x' = Λx (L = xᵀx)."""
    lam = np.array([-0.7, 0.4][:n])
    namespace = {"np": np, "math": math, "njit": lambda *a, **k: (lambda f: f)}

    def rhs_1(x, u, p, t, out):
        for j in range(n):
            out[j] = lam[j] * x[j]
        return sum(x[j] * x[j] for j in range(n))

    namespace["rhs_1"] = rhs_1
    namespace["vjp_1"] = None  # the adjoint kernels are not run here
    exec(compile(numba_backend.kernels_source(1, n, 0), "<kernels>", "exec"), namespace)
    x0 = np.array([1.0, -0.5][:n])
    U = np.zeros((N, 0))
    X = np.empty((N + 1, n))
    S, K, Ls = np.empty((N, 4, n)), np.empty((N, 4, n)), np.empty((N, 4))
    q = namespace["forward_1"](x0, U, np.zeros(0), 0.0, h, X, S, K, Ls)
    Xnt = np.empty((N + 1, n))
    qnt = namespace["forward_nt_1"](x0, U, np.zeros(0), 0.0, h, Xnt)
    return lam, x0, X, q, Xnt, qnt


def test_rendered_rk4_step_is_rk4s_stability_polynomial():
    """On x' = λx one RK4 step multiplies x by R(z) = 1 + z + z²/2 + z³/6 + z⁴/24,
    z = hλ; both forward kernels (with and without stage tape) do so."""
    N, h = 5, 0.1
    lam, x0, X, q, Xnt, qnt = _run_forward(N=N, h=h)
    z = h * lam
    R = 1 + z + z ** 2 / 2 + z ** 3 / 6 + z ** 4 / 24
    expected = x0 * R[None, :] ** np.arange(N + 1)[:, None]
    np.testing.assert_allclose(X, expected, rtol=1e-14, atol=0)
    np.testing.assert_array_equal(Xnt, X)  # the same arithmetic, bit for bit
    assert qnt == q


def test_rk4_tableau_is_consistent_and_fourth_order():
    a = [list(row) + [Fraction(0)] * (4 - len(row)) for row in RK4.a]
    b, c = RK4.b, RK4.c
    s = range(4)
    # Butcher's order conditions up to order 4 (the 8 rooted trees)
    assert sum(b) == 1
    assert sum(b[i] * c[i] for i in s) == Fraction(1, 2)
    assert sum(b[i] * c[i] ** 2 for i in s) == Fraction(1, 3)
    assert sum(b[i] * a[i][j] * c[j] for i in s for j in s) == Fraction(1, 6)
    assert sum(b[i] * c[i] ** 3 for i in s) == Fraction(1, 4)
    assert sum(b[i] * c[i] * a[i][j] * c[j] for i in s for j in s) == Fraction(1, 8)
    assert sum(b[i] * a[i][j] * c[j] ** 2 for i in s for j in s) == Fraction(1, 12)
    assert sum(b[i] * a[i][j] * a[j][k] * c[k] for i in s for j in s for k in s) == Fraction(1, 24)
    assert RK4.weights == (1.0, 2.0, 2.0, 1.0) and RK4.denominator == 6.0
    assert RK4.nodes == (0.0, 0.5, 0.5, 1.0) and RK4.coupling == (0.0, 0.5, 0.5, 1.0)


def test_tableau_refuses_inconsistent_coefficients():
    half, one = Fraction(1, 2), Fraction(1)
    with pytest.raises(ValueError, match="sums to 1/2, not to its node"):
        ButcherTableau(a=((), (half,)), b=(half, half), c=(Fraction(0), one))
    with pytest.raises(ValueError, match="weights b sum to 3/2"):
        ButcherTableau(a=((), (one,)), b=(one, half), c=(Fraction(0), one))
    with pytest.raises(ValueError, match="2 nodes"):
        ButcherTableau(a=((), (one,)), b=(half, half), c=(Fraction(0), one, one))
    # explicit midpoint reads only the previous slope; Kutta's 3/8 rule does not
    mid = ButcherTableau(a=((), (half,)), b=(Fraction(0), one), c=(Fraction(0), half))
    assert mid.coupling == (0.0, 0.5) and mid.weights == (0.0, 1.0)
    t = Fraction(1, 3)
    rule38 = ButcherTableau(a=((), (t,), (-t, one), (one, -one, one)),
                            b=(Fraction(1, 8), Fraction(3, 8), Fraction(3, 8), Fraction(1, 8)),
                            c=(Fraction(0), t, 2 * t, one))
    with pytest.raises(ValueError, match="more than the previous stage's slope"):
        rule38.coupling  # noqa: B018


def test_fragments_are_the_hand_written_rk4_text():
    f = RK4.fragments()
    assert f["C"] == "0.0 if s == 0 else (1.0 if s == 3 else 0.5)"
    assert f["W"] == "1.0 if (s == 0 or s == 3) else 2.0"
    assert f["A"] == "1.0 if s == 3 else 0.5"
    assert (f["STAGES"], f["LAST"], f["DEN"]) == ("4", "3", "6.0")
    assert RK4.weighted_sum("k{s}") == "k0 + 2.0 * k1 + 2.0 * k2 + k3"
    assert RK4.weighted_sum("k{s}", {2: "\n  "}) == "k0 + 2.0 * k1\n  + 2.0 * k2 + k3"
    # every stage value is what the expression gives
    for key, values, first in (("C", RK4.nodes, 0), ("W", RK4.weights, 0),
                               ("A", RK4.coupling[1:], 1)):
        for k, v in enumerate(values):
            assert eval(f[key], {"s": first + k}) == v  # our own generated text, not input
    assert stage_select((3.0, 1.0, 1.0, 2.0)) == "3.0 if s == 0 else (2.0 if s == 3 else 1.0)"


def test_render_fills_blocks_inline_names_and_sizes():
    template = ("def f___I__(X):\n"
                "    n = X.shape[0]  # kept\n"
                "    y = __V__\n"
                "    __BLOCK__\n"
                "    __EMPTY__\n"
                "    return g___I__(y)\n")
    out = render(template, {"n": 4}, I=2, V="n + 1", BLOCK="if y:\n    y = 0", EMPTY="")
    assert out == ("def f_2(X):\n"
                   "    n = 4  # kept\n"
                   "    y = n + 1\n"
                   "    if y:\n"
                   "        y = 0\n"
                   "    return g_2(y)\n")
    with pytest.raises(ValueError, match="__V__ has no value"):
        render(template, I=2, BLOCK="", EMPTY="")
    with pytest.raises(ValueError, match="assigned in no function of the template: m"):
        render(template, {"m": 1}, I=2, V="1", BLOCK="", EMPTY="")


def test_the_name_check_finds_what_a_template_gets_wrong():
    """The linter of these tests is not vacuous: a misspelt call and a
    duplicated kernel in a rendered template are found."""
    src = numba_backend.kernels_source(1, 2, 1)
    assert undefined_names(src.replace("rhs_1(", "rsh_1(", 1), _EXTERN) == {"rsh_1"}
    assert undefined_names(src, _EXTERN - {"vjp_1"}) == {"vjp_1"}
    assert "forward_1" in redefined(src + "\n" + src)
