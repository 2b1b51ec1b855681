"""What compiling a file may cost: exponents, expression size, derivative size,
singular mass matrices, and identical phases compiled once."""

from __future__ import annotations

import time

import numpy as np
import pytest
import sympy as sp

from mpdopt_cli.errors import ProblemError
from mpdopt_cli.spec import problem_from_dict
from mpdopt_cli.symbolic import build_model, compile_model
from mpdopt_cli.symbolic import compile as compile_module
from mpdopt_cli.symbolic.compile import (MAX_COMPILE_COST, compile_cost, phase_bodies,
                                         second_order_source, adjoint_source)
from mpdopt_cli.symbolic.parse import MAX_NODES, parse_expression, tree_size

v = sp.Symbol("v", real=True)


def parse(text):
    return parse_expression(text, {"v": v}, file="p.toml", path="phases[0].dynamics.v")


@pytest.mark.parametrize("text", ["v**(10**300)", "v**(2**70)", "v**1e300", "v**-(2**70)",
                                  "((v**1000)**1000)**1000", "v**999999 * v**999999"])
def test_huge_exponents_of_a_name_are_refused(text):
    with pytest.raises(ProblemError) as info:
        parse(text)
    assert "exponent is too large" in info.value.message
    assert info.value.path == "phases[0].dynamics.v" and info.value.file == "p.toml"


@pytest.mark.parametrize("text, expected", [("(v**1000)**1000", v**1000000),
                                            ("v**2.5", v**2.5), ("v**-3", v**-3)])
def test_ordinary_exponents_still_parse(text, expected):
    assert parse(text) == expected


def test_tree_size_counts_the_tree_as_written_out():
    x, y = sp.symbols("x y")
    for expr in (x, sp.sin(x) * y + 3, (x + y)**2 * sp.cos(x + y)):
        assert tree_size(expr) == sum(1 for _ in sp.preorder_traversal(expr))
    # shared subtrees are counted each time they occur, but cost one visit
    e = x
    for _ in range(200):
        e = sp.Function("f")(e, e)
    assert tree_size(e) == 2**201 - 1


def test_a_long_product_is_refused_before_sympy_builds_it():
    text = "*".join(f"sin(v+{k})" for k in range(1, 900))  # 9.7 kB
    assert len(text) < 10_000  # within the length limit: the size limit refuses it
    start = time.perf_counter()
    with pytest.raises(ProblemError) as info:
        parse(text)
    assert time.perf_counter() - start < 2.0
    assert "too large" in info.value.message and f"{MAX_NODES:,}" in info.value.message


def _problem(dynamics=None, mass=None, phases=1, **extra):
    states = ["x", "w"]
    phase = {"duration": 1.0, "steps": 5, "cost": {"Qu": 1.0}}
    if mass is None:
        phase["dynamics"] = dynamics or {"x": "w", "w": "-sin(x) + u"}
    else:
        phase["descriptor"] = {"mass_matrix": mass, "rhs": ["w", "-sin(x) + u"]}
    return problem_from_dict({"name": "p", "states": states, "controls": ["u"],
                              "parameters": {"a": 2.0},
                              "initial": {"x": 0.1, "w": 0.0},
                              "phases": [dict(phase) for _ in range(phases)], **extra},
                             file="p.toml")


@pytest.mark.parametrize("mass, path, words", [
    ([["1", "2"], ["2", "4"]], "phases[0].descriptor.mass_matrix", "singular"),
    ([["1", "a"], ["1/a", "1"]], "phases[0].descriptor.mass_matrix", "singular"),
    ([["cos(x)", "cos(x)"], ["w", "w"]], "phases[0].descriptor.mass_matrix", "every state"),
    ([["1", "0"], ["0", "x - x"]], "phases[0].descriptor.mass_matrix[1]", "row 1"),
    ([["1", "0"], ["x", "0"]], "phases[0].descriptor.mass_matrix", "column 1"),
])
def test_a_mass_matrix_singular_as_written_is_refused(mass, path, words):
    with pytest.raises(ProblemError) as info:
        build_model(_problem(mass=mass))
    assert info.value.path == path and info.value.file == "p.toml"
    assert words in info.value.message


def test_a_mass_matrix_singular_somewhere_only_is_accepted():
    # singular at x = 0 and x = 1 only: the solver's concern, not the file's
    model = build_model(_problem(mass=[["x*(1 - x)", "0"], ["0", "a"]]))
    assert model.phases[0].mass.shape == (2, 2)


def _links(n: int) -> list[list[str]]:
    """The mass matrix of an n-link pendulum in (q, w): identity, then a dense M(q)."""
    rows = []
    for i in range(2 * n):
        row = []
        for j in range(2 * n):
            if i < n or j < n:
                row.append("1" if i == j else "0")
            else:
                a, b = i - n + 1, j - n + 1
                row.append(f"{n - max(a, b) + 1}*cos(q{a} - q{b})" if a != b
                           else f"{n - a + 1}")
        rows.append(row)
    return rows


def test_a_five_link_dense_mass_matrix_is_refused_quickly():
    n = 5
    states = [f"q{i}" for i in range(1, n + 1)] + [f"w{i}" for i in range(1, n + 1)]
    rhs = [f"w{i}" for i in range(1, n + 1)] + [f"-sin(q{i}) + u" for i in range(1, n + 1)]
    problem = problem_from_dict({
        "name": "links", "states": states, "controls": ["u"],
        "initial": dict.fromkeys(states, 0.1),
        "phases": [{"duration": 1.0, "steps": 5,
                    "descriptor": {"mass_matrix": _links(n), "rhs": rhs}}]}, file="l.toml")
    start = time.perf_counter()
    model = build_model(problem)
    with pytest.raises(ProblemError) as info:
        compile_model(model)
    assert time.perf_counter() - start < 15.0  # unbounded: no answer in minutes
    assert info.value.path == "phases[0].descriptor" and info.value.file == "l.toml"
    assert "too costly" in info.value.message


def test_a_product_of_thirty_sines_is_refused_before_differentiating():
    product = "*".join(f"sin(x + {k})" for k in range(1, 31))
    model = build_model(_problem(dynamics={"x": "w", "w": f"u + {product}"}))
    start = time.perf_counter()
    with pytest.raises(ProblemError) as info:
        compile_model(model)
    assert time.perf_counter() - start < 5.0  # unbounded: about a minute
    assert info.value.path == "phases[0].dynamics"


def test_the_derivative_estimate_follows_the_real_derivative():
    # the estimate is an upper bound of the size of one derivative, within a small factor
    x = sp.Symbol("x")
    from mpdopt_cli.symbolic.compile import _derivative_size
    for k in (2, 5, 10, 20):
        e = sp.Mul(*[sp.sin(x + j) for j in range(1, k + 1)])
        real = tree_size(sp.diff(e, x))
        assert real <= _derivative_size(e, {x}) <= 3 * real


def test_every_example_is_within_the_compile_limit():
    from pathlib import Path

    from mpdopt_cli.spec import load_problem
    root = Path(__file__).resolve().parents[2] / "problems"
    for path in sorted(root.glob("rover-upright*.toml")) + [root / "cartpole-swingup.toml"]:
        model = build_model(load_problem(path))
        for ph in model.phases:
            assert compile_cost(model, ph)[0] < MAX_COMPILE_COST / 4, path


# --- identical phases share one body ---------------------------------------------------

def test_identical_phases_are_generated_once(monkeypatch, tmp_path):
    monkeypatch.setenv("MPDOPT_CACHE_DIR", str(tmp_path / "cache"))
    calls = []
    real = compile_module.generate
    monkeypatch.setattr(compile_module, "generate",
                        lambda label, *a, **k: calls.append(label) or real(label, *a, **k))
    problem = _problem(phases=6)
    problem.phases[3].steps = 7          # numbers differ, expressions do not
    problem.phases[4].duration = 0.5
    model = build_model(problem)
    assert phase_bodies(model) == [0] * 6
    compiled = compile_model(model)
    assert compiled.bodies == [0] * 6
    assert sorted(set(calls)) == ["jac_0", "point_0", "point_grad_0", "rhs_0"]
    assert all(ph.rhs is compiled.phases[0].rhs for ph in compiled.phases)
    # the backends' names are all there: one body, then aliases
    numba = compiled.sources["numba"]
    assert numba.count("def rhs_") == 1 and "rhs_5 = rhs_0" in numba
    vjp = adjoint_source(compiled)
    hess, active = second_order_source(compiled)
    assert vjp.count("def vjp_") == 1 and "vjp_5 = vjp_0" in vjp
    assert hess.count("def hess_") == 1 and "point_hess_5 = point_hess_0" in hess
    assert active["hess_5"] == active["hess_0"]
    for source in (numba, vjp, hess):
        compile(source, "<generated>", "exec")  # valid Python as a whole


def test_shared_bodies_evaluate_like_separate_ones(monkeypatch, tmp_path):
    """The same J and gradient as with every phase compiled on its own."""
    from mpdopt_cli.backends import make_backend
    monkeypatch.setenv("MPDOPT_CACHE_DIR", str(tmp_path / "cache"))
    problem = _problem(phases=3)
    problem.phases[0].dynamics["w"] = "-a*sin(x) + u"   # one different, two alike
    shared = compile_model(build_model(problem))
    assert shared.bodies == [0, 1, 1]
    monkeypatch.setattr(compile_module, "phase_bodies",
                        lambda model: list(range(len(model.phases))))
    monkeypatch.setenv("MPDOPT_CACHE_DIR", str(tmp_path / "cache2"))
    separate = compile_model(build_model(problem))
    assert separate.bodies == [0, 1, 2]
    rng = np.random.default_rng(1)
    U = [rng.normal(size=(ph.steps, 1)) for ph in problem.phases]
    T = np.array([ph.duration for ph in problem.phases])
    a = make_backend("numpy", shared).evaluate(U, T)
    b = make_backend("numpy", separate).evaluate(U, T)
    assert np.isfinite(a.cost) and a.cost == b.cost
    for ga, gb in zip(a.grad_u, b.grad_u):
        assert np.array_equal(ga, gb)


def test_forty_identical_phases_compile_in_the_time_of_one(monkeypatch, tmp_path):
    monkeypatch.setenv("MPDOPT_CACHE_DIR", str(tmp_path / "cache"))
    start = time.perf_counter()
    compiled = compile_model(build_model(_problem(phases=40)))
    adjoint_source(compiled)
    second_order_source(compiled)
    assert time.perf_counter() - start < 20.0  # before: 40 times one phase's work
    assert len(compiled.phases) == 40 and set(compiled.bodies) == {0}
