"""The gradient is the exact discrete adjoint of what is integrated.

Reference: the complex step on the numpy backend, which differentiates the
same discrete J without subtraction error, so agreement to 1e-10 relative
(the adjoint and the complex step round differently, ~1e-14 in practice) is
only possible when every RK4 stage, every phase jump and every point term
of the adjoint is right.
"""

import numpy as np
import pytest

from tests.helpers import complex_step_gradient, prepared, problem_dict, random_w

CASES = [
    dict(phases=1),
    dict(phases=2),
    dict(phases=3),
    dict(phases=1, descriptor=True),
    dict(phases=2, descriptor=True),
    dict(phases=3, descriptor=True),
    dict(phases=2, point_uses_u=False),
    dict(phases=1, smoothing=True),
    dict(phases=2, smoothing=True),
    dict(phases=3, descriptor=True, smoothing=True),
    dict(phases=2, optimize_duration=True),
    dict(phases=3, descriptor=True, optimize_duration=True),
    dict(phases=2, smoothing=True, optimize_duration=True),
    # Bounded smoothed controls: the decision vector holds u's node values.
    dict(phases=2, smoothing=True, bounded=True),
    dict(phases=2, descriptor=True, smoothing=True, bounded=True, optimize_duration=True),
]


def _id(case):
    return "-".join(f"{k}={v}" for k, v in case.items())


@pytest.mark.parametrize("case", CASES, ids=_id)
def test_gradient_matches_complex_step(case):
    prep = prepared(problem_dict(**case))
    w = random_w(prep, seed=len(case))
    J, g = prep.layout.fun(w)
    ref = complex_step_gradient(prep, w)
    assert np.isfinite(J)
    err = np.max(np.abs(g - ref)) / np.max(np.abs(ref))
    assert err < 1e-10, f"relative gradient error {err:.2e}"


# Each numba case compiles a module (the slow part of this file, cold): a
# subset covering every form, phase layout, smoothing, node controls and
# optimised durations, whose models the other numba tests below reuse (a
# model compiled once serves every test of the session, tests/optimize's
# ddp tests included).  Three explicit phases; three with both forms and
# smoothing; three with both forms and durations; two with both forms,
# smoothing, node controls and durations.
NUMBA_CASES = [CASES[2], CASES[9], CASES[11], CASES[14]]


@pytest.mark.parametrize("case", NUMBA_CASES, ids=_id)
def test_numba_matches_numpy(case):
    """The compiled backend computes the same J and gradient to 1e-12."""
    data = problem_dict(**case)
    ref, fast = prepared(data, "numpy"), prepared(data, "numba")
    w = random_w(ref, seed=3)
    J0, g0 = ref.layout.fun(w)
    J1, g1 = fast.layout.fun(w)
    assert abs(J1 - J0) <= 1e-12 * abs(J0)
    assert np.max(np.abs(g1 - g0)) <= 1e-12 * np.max(np.abs(g0))


def test_batched_numpy_matches_single():
    prep = prepared(problem_dict(phases=2, descriptor=True))
    ws = [random_w(prep, seed=s) for s in range(4)]
    splits = [prep.layout.split(w) for w in ws]
    U = [np.stack([s[0][i] for s in splits]) for i in range(2)]
    T = np.stack([s[1] for s in splits])
    ev = prep.backend.evaluate_batch(U, T)
    for b, w in enumerate(ws):
        J, g = prep.layout.fun(w)
        assert ev.cost[b] == pytest.approx(J, rel=1e-14)
        np.testing.assert_allclose(np.concatenate([ev.grad_u[0][b].ravel(),
                                                   ev.grad_u[1][b].ravel()]), g,
                                   rtol=1e-13, atol=1e-13 * np.abs(g).max())


@pytest.mark.parametrize("descriptor", [False, True])
def test_gradient_with_fixed_horizon(descriptor):
    """Durations projected onto Σ T = horizon (one of them at its bound)."""
    data = problem_dict(phases=3, descriptor=descriptor, optimize_duration=True)
    data["horizon"] = sum(p["duration"] for p in data["phases"])
    data["phases"][0]["duration_bounds"] = [0.1, 0.75]
    prep = prepared(data)
    w = random_w(prep, seed=1)
    w[-3:] = [0.9, 0.8, 1.0]
    T = prep.layout.split(w)[1]
    assert T.sum() == pytest.approx(data["horizon"], rel=1e-15)
    assert T[0] == 0.75
    g = prep.layout.gradient_vector(prep.layout.evaluate(w), w)
    ref = complex_step_gradient(prep, w)
    assert np.max(np.abs(g - ref)) / np.max(np.abs(ref)) < 1e-10
    # What the optimiser sees adds ½|z - P(z)|², zero on the feasible set:
    # its gradient against central differences of the cost it sees (δ = 1e-6,
    # error O(δ²) on this smooth branch of the projection).
    _, g_seen = prep.layout.fun(w)
    d = 1e-6
    fd = [(prep.layout.cost(w + d * e) - prep.layout.cost(w - d * e)) / (2 * d)
          for e in np.eye(w.size)[-3:]]
    np.testing.assert_allclose(g_seen[-3:], fd, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("case", [CASES[1], CASES[5], CASES[8], CASES[-1]], ids=_id)
def test_hessian_vector_product(case):
    """H p against central differences of the exact gradient.

    Central differences with step δ = 1e-5 err by O(δ²|∇³J|) + O(ε_mach|∇J|/δ)
    ≈ 1e-9 relative here; the complex-step product must agree to 1e-6 and be
    symmetric (qᵀHp = pᵀHq) to 1e-10, which a wrong second-order term breaks.
    """
    prep = prepared(problem_dict(**case))
    w = random_w(prep, seed=5)
    rng = np.random.default_rng(7)
    p, q = rng.standard_normal(w.size), rng.standard_normal(w.size)
    Hp = prep.layout.hessp(w, p)
    d = 1e-5
    fd = (prep.layout.fun(w + d * p)[1] - prep.layout.fun(w - d * p)[1]) / (2 * d)
    assert np.max(np.abs(Hp - fd)) <= 1e-6 * np.max(np.abs(fd))
    Hq = prep.layout.hessp(w, q)
    assert q @ Hp == pytest.approx(p @ Hq, rel=1e-10)


@pytest.mark.parametrize("case, negative_cube", [
    (CASES[14], False),
    # Phase 2 has th**3 at a negative th: an integer power must stay exact
    # in complex arithmetic (numba's complex ** int is not).
    (CASES[2], True),
], ids=lambda v: _id(v) if isinstance(v, dict) else None)
def test_numba_hessian_vector_product_matches_numpy(case, negative_cube):
    """The compiled backend's complex sweep gives the reference's H p."""
    data = problem_dict(**case)
    ref, fast = prepared(data, "numpy"), prepared(data, "numba")
    w = random_w(ref, seed=11)
    p = np.random.default_rng(2).standard_normal(w.size)
    if negative_cube:  # the trajectory is the one the comment above is about
        assert "th**3" in str(data["phases"][1])
        assert ref.layout.evaluate(w).states[1][:, 0].min() < 0
    Hp0, Hp1 = ref.layout.hessp(w, p), fast.layout.hessp(w, p)
    assert fast.layout.reference is fast.backend
    assert np.max(np.abs(Hp1 - Hp0)) <= 1e-12 * np.max(np.abs(Hp0))


@pytest.mark.parametrize("case", [CASES[11], CASES[14]], ids=_id)
def test_cost_only_sweep_is_the_same_j(case):
    """The forward sweep without tape computes bit for bit the J of the full one."""
    data = problem_dict(**case)
    fast, ref = prepared(data, "numba"), prepared(data, "numpy")
    w = random_w(fast, seed=9)
    U, T = fast.layout.split(w)
    assert fast.backend.cost(U, T) == fast.backend.evaluate(U, T).cost
    assert fast.backend.cost(U, T) == pytest.approx(ref.backend.cost(U, T), rel=1e-13)


def test_lean_gradient_is_the_evaluation_gradient():
    """The compiled backend's (J, ∇J) without the states (what ``Layout.fun``
    calls) is the full evaluation's, bit for bit (the same sweep), here with
    node controls, a descriptor phase and optimised durations."""
    prep = prepared(problem_dict(**CASES[14]), "numba")
    lay = prep.layout
    w = random_w(prep, seed=4)
    J, g = lay.fun(w)
    ev = lay.evaluate(w)
    assert J == ev.cost + lay.objective.consistency(w)[0]
    assert np.array_equal(g, lay.gradient_vector(ev, w) + lay.objective.consistency(w)[1])
