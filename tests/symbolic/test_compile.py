"""The compiled model: exact derivatives, a cache key that follows the model, the cache.

:func:`~mpdopt_cli.symbolic.compile.compile_model` is checked on a two-state
problem with the numpy dialect only (nothing here imports numba): its
Jacobians against central differences of its own right-hand side, its key
against changes that must and must not give new code, and its cached source
against a second compile (which generates nothing) and a damaged entry
(which is generated again).
"""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from mpdopt_cli.spec import problem_from_dict
from mpdopt_cli.symbolic import build_model, compile_model
from mpdopt_cli.symbolic import compile as compile_module

PROBLEM = {
    "name": "compile-check", "states": ["th", "w"], "controls": ["u"],
    "parameters": {"a": 1.3, "c": 0.2}, "initial": {"th": 0.4, "w": -0.2},
    "phases": [{"name": "p1", "duration": 0.8, "steps": 6,
                "dynamics": {"th": "w", "w": "-a*sin(th) - c*w*t + u**3"},
                "cost": {"running": "th**2*u + cos(w)*t", "terminal": "th*w**2"},
                "point_constraint": {"f": ["th - 0.5", "w*u + t"], "Q": 10.0}}],
}


def problem(**change):
    data = copy.deepcopy(PROBLEM)
    for path, value in change.items():
        where = data
        *head, last = path.split("__")
        for key in head:
            where = where[int(key)] if isinstance(where, list) else where[key]
        where[last] = value
    return problem_from_dict(data)


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("MPDOPT_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.fixture(scope="module")
def compiled():
    return compile_model(build_model(problem()))


def central(fn, z, h=1e-6):
    """d fn / d z[..., j] for every j by central differences (columns last)."""
    cols = []
    for j in range(z.shape[-1]):
        e = np.zeros_like(z)
        e[..., j] = h
        cols.append((fn(z + e) - fn(z - e)) / (2 * h))
    return np.stack(cols, axis=-1)


def test_the_jacobians_are_the_derivatives_of_the_right_hand_side(compiled):
    rng = np.random.default_rng(5)
    ph = compiled.phases[0]
    x, u, t, p = rng.normal(size=(4, 2)), rng.normal(size=(4, 1)), rng.uniform(0, 1, 4), compiled.p
    f_x, f_u, f_t, L_x, L_u, L_t = ph.jac(x, u, p, t)
    for k, (d_x, d_u, d_t) in enumerate(((f_x, f_u, f_t), (L_x, L_u, L_t))):
        def part(x_, u_, t_):
            return ph.rhs(x_, u_, p, t_)[k]
        np.testing.assert_allclose(d_x, central(lambda z: part(z, u, t), x), rtol=1e-7, atol=1e-8)
        np.testing.assert_allclose(d_u, central(lambda z: part(x, z, t), u), rtol=1e-7, atol=1e-8)
        d_t_fd = central(lambda z: part(x, u, z[..., 0]), t[:, None])[..., 0]
        np.testing.assert_allclose(d_t, d_t_fd, rtol=1e-7, atol=1e-8)
    Phi_x, Phi_u, Phi_t = ph.point_grad(x, u, p, t)
    Phi = lambda x_, u_, t_: ph.point(x_, u_, p, t_)[0]  # noqa: E731
    np.testing.assert_allclose(Phi_x, central(lambda z: Phi(z, u, t), x), rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(Phi_u, central(lambda z: Phi(x, z, t), u), rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(Phi_t, central(lambda z: Phi(x, u, z[..., 0]), t[:, None])[..., 0],
                               rtol=1e-7, atol=1e-8)  # through the penalty on w u + t
    res = ph.point(x, u, p, t)[1]
    np.testing.assert_allclose(res, np.stack([x[:, 0] - 0.5, x[:, 1] * u[:, 0] + t], -1))


def test_the_key_follows_the_expressions_not_the_numbers():
    key = compile_module.model_key
    base = key(build_model(problem()))
    same = {"parameters": {"a": 2.0, "c": 0.1}, "initial": {"th": 1.0, "w": 0.0},
            "phases__0__steps": 9, "phases__0__duration": 1.5, "name": "renamed"}
    for path, value in same.items():  # run-time inputs: the generated code is reused
        assert key(build_model(problem(**{path: value}))) == base, path
    other = {"phases__0__dynamics": {"th": "w", "w": "-a*sin(th) - c*w*t + u**2"},
             "phases__0__cost": {"running": "th**2*u", "terminal": "th*w**2"},
             "states": ["w", "th"]}
    keys = {base}
    for path, value in other.items():
        keys.add(key(build_model(problem(**{path: value}))))
    assert len(keys) == 1 + len(other)


def test_a_second_compile_reads_the_cached_source(cache, monkeypatch):
    model = build_model(problem())
    first = compile_model(model)
    entry = cache / f"model_{first.key}.json"
    assert entry.is_file()

    def refuse(*args, **kwargs):
        raise AssertionError("generated again despite the cache")

    monkeypatch.setattr(compile_module, "generate", refuse)
    second = compile_model(build_model(problem()))
    assert second.sources == first.sources
    x, u = np.array([[0.3, -0.1]]), np.array([[0.7]])
    for a, b in zip(first.phases[0].jac(x, u, first.p, 0.2),
                    second.phases[0].jac(x, u, second.p, 0.2)):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("damage", ["truncated", "other keys", "not json"])
def test_a_damaged_entry_is_generated_again(cache, damage):
    first = compile_model(build_model(problem()))
    entry = cache / f"model_{first.key}.json"
    text = entry.read_text()
    if damage == "truncated":
        entry.write_text(text[: len(text) // 2])
    elif damage == "other keys":  # a valid document of the wrong form
        from mpdopt_cli import cache as cache_module
        cache_module.write_json(entry.name, {"numpy": ["def rhs_0(:"]})
    else:
        entry.write_bytes(b"\xff\xfe(((")
    again = compile_model(build_model(problem()))
    assert again.sources == first.sources
    body = entry.read_text().partition("\n")[2]
    assert set(json.loads(body)) == {"numpy", "numba"}  # rewritten whole


def test_a_repeated_phase_shares_the_body_of_the_first(cache):
    data = copy.deepcopy(PROBLEM)
    second = copy.deepcopy(data["phases"][0])
    second.update(name="p2", duration=0.5, steps=4)  # other numbers, same expressions
    data["phases"].append(second)
    compiled = compile_model(build_model(problem_from_dict(data)))
    assert compiled.bodies == [0, 0]
    assert compiled.phases[1].rhs is compiled.phases[0].rhs
    assert "rhs_1 = rhs_0" in compiled.sources["numpy"]
    assert "rhs_1 = rhs_0" in compiled.sources["numba"]
