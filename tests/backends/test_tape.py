"""The tape backend: the numpy reference's J and gradient, with no compile per model.

The references are independent of the tape: the numpy backend (generated
numpy source of the same expressions) for whole sweeps, and sympy's own
evaluation of an expression and of its derivative for single instructions.
The interpreter is compiled once for the test cache folder (the first test
that runs it pays numba's compile, every later one loads it).
"""

from __future__ import annotations

import ast
import copy
import math
import sys
import uuid

import numpy as np
import pytest
import sympy as sp

from tests.helpers import prepared, problem_dict, random_w
from mpdopt_cli import api
from mpdopt_cli.spec import problem_from_dict
from mpdopt_cli.symbolic import tape as tp
from mpdopt_cli.symbolic.codegen import Output
from mpdopt_cli.symbolic.functions import RealAbs, RealSign

pytest.importorskip("numba")

from mpdopt_cli.backends import tape_vm  # noqa: E402  (needs numba)

#: Every dynamics form and phase layout the tape supports, as in test_adjoint_gradient.
CASES = [
    dict(phases=3),
    dict(phases=3, descriptor=True, smoothing=True),
    dict(phases=2, optimize_duration=True),
    dict(phases=2, descriptor=True, smoothing=True, bounded=True, optimize_duration=True),
]


def _id(case):
    return "-".join(f"{k}={v}" for k, v in case.items())


@pytest.mark.parametrize("case", CASES, ids=_id)
def test_tape_matches_numpy(case):
    data = problem_dict(**case)
    ref, tape = prepared(data, "numpy"), prepared(data, "tape")
    assert tape.backend.name == "tape"
    w = random_w(ref, seed=3)
    J0, g0 = ref.layout.fun(w)
    J1, g1 = tape.layout.fun(w)  # the lean path (cost_and_gradient)
    assert abs(J1 - J0) <= 1e-12 * abs(J0)
    assert np.max(np.abs(g1 - g0)) <= 1e-12 * np.max(np.abs(g0))
    U, T = ref.layout.split(w)
    e0, e1 = ref.backend.evaluate(U, T), tape.backend.evaluate(U, T)
    assert abs(e1.cost - e0.cost) <= 1e-12 * abs(e0.cost)
    for a, b in zip(e0.states, e1.states):
        assert np.max(np.abs(a - b)) <= 1e-12 * np.max(np.abs(a))
    for a, b in zip(e0.residuals, e1.residuals):
        assert np.allclose(a, b, rtol=1e-12, atol=1e-14)
    assert np.max(np.abs(e1.grad_T - e0.grad_T)) <= 1e-12 * np.max(np.abs(e0.grad_T))
    assert tape.backend.cost(U, T) == pytest.approx(e0.cost, rel=1e-12)


@pytest.mark.parametrize("case", [CASES[0], CASES[3]], ids=_id)
def test_tape_is_the_compiled_arithmetic(case):
    """Lowered from the numba dialect, the tape rounds as the specialised kernels do:
    J and the gradient are bit for bit those of the numba backend (so an optimiser
    takes the same iterations on either)."""
    from mpdopt_cli.backends.numba_backend import NumbaBackend

    tape = prepared(problem_dict(**case), "tape")
    fast = NumbaBackend(tape.compiled)  # (the sweep module only: no method's kernels)
    w = random_w(tape, seed=4)
    U, T = tape.layout.split_flat(w)
    J0, g0, gT0 = fast.cost_and_gradient(U, T)
    J1, g1, gT1 = tape.backend.cost_and_gradient(U, T)
    assert J1 == J0 and np.array_equal(g1, g0) and np.array_equal(gT1, gT0)
    assert tape.backend.cost(U, T) == fast.cost(U, T)


def test_hessian_vector_product_in_complex_arithmetic():
    """hessp runs the tape itself in complex128 (complex_ok): the numpy reference's H p."""
    data = problem_dict(phases=2, descriptor=True, optimize_duration=True)
    ref, tape = prepared(data, "numpy"), prepared(data, "tape")
    assert tape.layout.reference is tape.backend
    w = random_w(ref, seed=5)
    v = np.random.default_rng(1).standard_normal(w.size)
    h0, h1 = ref.layout.hessp(w, v), tape.layout.hessp(w, v)
    assert np.max(np.abs(h1 - h0)) <= 1e-10 * np.max(np.abs(h0))


RESETS = {
    "name": "tape-resets",
    "states": ["y", "vy"], "controls": ["u"],
    "parameters": {"g": 2.0, "e": 0.7},
    "initial": {"y": 1.0, "vy": 0.3},
    "phases": [
        {"name": "fall", "duration": 0.9, "steps": 5, "duration_bounds": [0.2, 2.0],
         "guard": "y + 0.05*t", "dynamics": {"y": "vy", "vy": "u - g - 0.1*vy*y"},
         "cost": {"Qx": [0.2, 0.1], "Qu": 0.5, "running": "0.1*sin(t)*u*y"}},
        {"name": "rise", "duration": 0.6, "steps": 4, "optimize_duration": True,
         "duration_bounds": [0.1, 2.0],
         "reset": {"vy": "-e*vy + 0.3*sin(t)*y + 0.1*t", "y": "y + 0.2*t*vy**2"},
         "dynamics": {"y": "vy", "vy": "u*cos(t) - g"},
         "cost": {"Qu": 0.3, "terminal": "y**2*vy"}},
    ],
    "solver": {"method": "lbfgs", "backend": "numpy"},
}


def test_resets_and_node_terms_match_numpy():
    """Resets (R_xᵀ, R_t) and a guard's node terms (the seeded adjoint) against numpy."""
    preps = [api.Prepared(problem_from_dict(copy.deepcopy(RESETS)), b) for b in ("numpy", "tape")]
    rng = np.random.default_rng(2)
    w = preps[0].layout.initial() + 0.4 * rng.standard_normal(preps[0].layout.size)
    w[preps[0].layout.n_controls:] = [0.8, 0.55]
    for prep in preps:  # the same multipliers, so the node terms matter
        assert prep.layout.node_terms is not None
        state = prep.hard.state
        r = np.random.default_rng(7)
        for k, lam in enumerate(state.lam):
            lam[:] = r.uniform(-1, 1, lam.shape)
            state.penalty[k] = r.uniform(1, 10)
    (J0, g0), (J1, g1) = (p.layout.fun(w) for p in preps)
    assert abs(J1 - J0) <= 1e-12 * abs(J0)
    assert np.max(np.abs(g1 - g0)) <= 1e-12 * np.max(np.abs(g0))
    U, T = preps[0].layout.split(w)  # without the node terms: the plain sweep
    e0, e1 = (p.backend.evaluate(U, T) for p in preps)
    assert abs(e1.cost - e0.cost) <= 1e-12 * abs(e0.cost)
    assert np.max(np.abs(e1.grad_T - e0.grad_T)) <= 1e-12 * np.max(np.abs(e0.grad_T))
    for a, b in zip(e0.grad_u, e1.grad_u):
        assert np.max(np.abs(a - b)) <= 1e-12 * max(1.0, np.max(np.abs(a)))


def test_blow_up_is_an_infinite_cost_and_a_failure():
    data = problem_dict(phases=1)
    data["phases"][0]["dynamics"] = {"th": "w", "w": "exp(50*w) + u"}
    ref, tape = prepared(data, "numpy"), prepared(data, "tape")
    U = [np.full((6, 1), 5.0)]
    T = np.array([0.7])
    e0, e1 = ref.backend.evaluate(U, T), tape.backend.evaluate(U, T)
    assert e0.cost == e1.cost == np.inf
    assert e1.failure == e0.failure
    assert tape.backend.cost(U, T) == np.inf
    assert tape.backend.cost_and_gradient(U, T) == (np.inf, None, None)


# --- single instructions against sympy ------------------------------------

X = sp.symbols("x0:2", real=True)
TS = sp.Symbol("t", real=True)
#: One expression per instruction, each through a chain rule (the complex
#: step of its derivative checks the complex arithmetic of each).
EXPRS = [
    sp.sin(X[0] * X[1]), sp.cos(X[0]) - X[1], sp.tan(X[0] / 3), sp.asin(X[0] / 2),
    sp.acos(X[0] / 2), sp.atan(X[0] * X[1]), sp.atan2(X[1] - 1, X[0] + 0.5),
    sp.atan2(X[0], -X[1]), sp.sinh(X[0]), sp.cosh(X[1] * X[0]), sp.tanh(2 * X[0]),
    sp.exp(-X[0] * TS), sp.log(1 + X[1] ** 2), sp.sqrt(2 + X[0]), 1 / sp.sqrt(3 + X[1]),
    RealAbs(X[0] - 0.7), RealAbs(X[1] + 1) * X[0], RealSign(X[0] - X[1]) * X[1],
    X[0] ** 5 * X[1] ** -3, (1 + X[0] ** 2) ** sp.Rational(3, 2), (2 + X[1]) ** X[0],
    -X[0] / 7 + sp.pi * X[1] - sp.E, X[0] ** 11,
]


def _run(code, consts, n_reg, lay, x, t=0.3):
    dtype = np.asarray(x).dtype
    out = np.empty(len(EXPRS), dtype)
    reg = np.zeros(n_reg, dtype)
    reg[:len(consts)] = consts  # the constants' registers of resolved code
    tape_vm.run(code, 0, len(code), consts, np.asarray(x), np.zeros(0, dtype),
                np.zeros(0, dtype), dtype.type(t), reg, out, 1j if dtype.kind == "c" else 0.0,
                lay)
    return out


def _both(tape):
    """The tape as lowered (loads; its inputs copied to spare registers) and resolved."""
    spare = tape.n_reg
    codes, consts, n_reg, lay = tp.resolve([tape], 2, 0, 0)
    return [(tape.code, tape.consts, spare + 3, np.array([spare, spare + 2, spare + 2,
                                                          spare + 2])),
            (codes[0], consts, n_reg, lay)]


@pytest.mark.parametrize("x", [(0.4, -0.9), (-0.6, 1.3)])
def test_every_instruction_value_and_complex_step(x):
    tape = tp.lower([Output("v", sp.Matrix(EXPRS))], list(X), [], [], TS)
    ops = set(tape.code[:, 0].tolist())
    assert set(tp.OPCODE_NAMES) - ops == {tp.LU, tp.LP}  # every instruction is exercised
    point = {X[0]: x[0], X[1]: x[1], TS: 0.3}
    want = np.array([float(e.subs(point)) for e in EXPRS])
    eps = 1e-30
    want_d = np.array([float(sp.diff(e, X[0]).subs(point)) for e in EXPRS])
    resolved = _both(tape)[1][0]
    assert not set(resolved[:, 0].tolist()) & {tp.LX, tp.LU, tp.LP, tp.LT, tp.LC}
    for args in _both(tape):
        got = _run(*args, np.array(x))
        assert np.allclose(got, want, rtol=1e-14, atol=1e-15)
        got_d = _run(*args, np.array([x[0] + 1j * eps, x[1]])).imag / eps
        assert np.allclose(got_d, want_d, rtol=1e-13, atol=1e-15)


def test_unsupported_node_is_refused():
    with pytest.raises(tp.TapeError, match="floor"):
        tp.lower([Output("v", sp.floor(X[0]))], list(X), [], [], TS)
    with pytest.raises(tp.TapeError, match="not a finite real"):
        tp.lower([Output("v", X[0] + sp.I)], list(X), [], [], TS)
    source = "def f_0(x, u, p, t, out_v):\n    out_v[0] = numpy.floor(x[0])\n"
    fn = ast.parse(source).body[0]
    with pytest.raises(tp.TapeError, match="floor"):
        tp.lower_source(fn, [("v", (1,))])
    fn = ast.parse("def f_0(x, u, p, t, out_v):\n    out_v[0] = open('f')\n").body[0]
    with pytest.raises(tp.TapeError):
        tp.lower_source(fn, [("v", (1,))])


def test_printed_source_lowers_to_the_same_values():
    """The numba dialect of every instruction's expression, lowered from its syntax
    tree, gives what the sympy lowering gives (sympy's values, above)."""
    from mpdopt_cli.symbolic.codegen import generate

    source = generate("f_0", [Output("v", sp.Matrix(EXPRS))], list(X), [], [], TS, "numba")
    tape = tp.lower_source(ast.parse(source).body[0], [("v", (len(EXPRS),))])
    direct = tp.lower([Output("v", sp.Matrix(EXPRS))], list(X), [], [], TS)
    for x in [(0.4, -0.9), (-0.6, 1.3 + 1e-30j)]:
        xs = np.array(x, complex)
        for (a, b) in zip(_both(tape), _both(direct)):
            assert np.allclose(_run(*a, xs), _run(*b, xs), rtol=1e-14, atol=1e-15)
            assert np.allclose(_run(*a, xs).imag, _run(*b, xs).imag, rtol=1e-13, atol=1e-45)


# --- no compilation for a new model ---------------------------------------

def _compiled_files(root):
    return {p for p in root.rglob("*") if p.suffix in (".nbi", ".nbc", ".py")}


def _signatures():
    return {name: len(f.signatures) for name, f in vars(tape_vm).items()
            if hasattr(f, "signatures")}


def test_a_new_model_compiles_nothing(tmp_path, monkeypatch):
    """After one model, a model never seen (a fresh constant in its dynamics) runs
    with no new compiled signature, no generated module and no file of numba's cache.

    The new model is built in a cache folder of its own (the interpreter, loaded
    from the test cache folder before, stays loaded), so the folder watched holds
    this model's files alone, whatever other tests write into theirs meanwhile."""
    warm = prepared(problem_dict(phases=2), "tape")
    warm.layout.fun(random_w(warm))
    before_sigs = _signatures()
    before_modules = {m for m in sys.modules if m.startswith("mpdopt_gen")}
    monkeypatch.setenv("MPDOPT_CACHE_DIR", str(tmp_path))
    data = problem_dict(phases=2)
    k = 1 + uuid.uuid4().int % 10 ** 6 / 10 ** 7  # a model no cache has met
    data["phases"][0]["dynamics"]["w"] = f"-a*sin(th) - {k!r}*c*w + u*cos(t)"
    fresh = prepared(data, "tape")
    J, g = fresh.layout.fun(random_w(fresh))
    assert math.isfinite(J) and np.isfinite(g).all()
    assert _signatures() == before_sigs
    assert {m for m in sys.modules if m.startswith("mpdopt_gen")} == before_modules
    assert any(tmp_path.glob("tape_*.json"))  # the model was lowered in that folder
    assert _compiled_files(tmp_path) == set()
