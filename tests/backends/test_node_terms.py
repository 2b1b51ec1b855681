"""Node terms: a hook's cost on the node states enters J and its exact gradient.

Reference: the complex step of J on the numpy backend, through the hook
itself (complex states, controls and node times), so the backend's use of
the hook's seeds (dx at every node, du, dt through the node times
t_{i,k} = t_start,i + k T_i/N_i) is checked against the J it evaluates,
independently of how the adjoint carries them.  The compiled backend must
give the same J and gradient.
"""

import numpy as np
import pytest

from tests.helpers import prepared, problem_dict, random_w
from mpdopt_cli.backends import numpy_backend
from mpdopt_cli.backends.base import NodeTerms


def make_hook(use_x=True, use_u=True, use_t=True, with_dt=True):
    """c = Σ_i Σ_k w_k (a·x_k + b·u_k + c·t_k)² + Σ sin terms, with its exact derivatives.

    At a phase's last node u is the phase's last control (as in the
    contract's node rows), so that node's u-derivative folds into row N - 1.
    """
    def hook(states, controls, times, p):
        cost = 0.0
        dx, du, dt = [], [], []
        for i, (X, U, t) in enumerate(zip(states, controls, times)):
            N, n = X.shape[0] - 1, X.shape[1]
            m = U.shape[1]
            a = np.linspace(0.3, 0.9, n) * use_x
            b = np.linspace(-0.5, 0.4, m) * use_u if m > 1 else np.full(m, 0.8 * use_u)
            c = 0.7 * (i + 1) * use_t
            Ue = np.vstack([U, U[-1:]])
            s = X @ a + Ue @ b + c * t
            wk = 1.0 + 0.1 * np.arange(N + 1)
            sx = X[:, 0] * use_x
            su = Ue[:, 0] * use_u if m else 0.0 * t
            st = t * use_t
            cost = cost + np.sum(wk * s ** 2) + np.sum(np.sin(sx + su + st) * (1.0 + p[0]))
            g = 2.0 * wk * s
            cs = np.cos(sx + su + st) * (1.0 + p[0])
            dxi = g[:, None] * a[None, :]
            dxi[:, 0] += cs * use_x
            gu = g[:, None] * b[None, :]
            if m:
                gu[:, 0] += cs * use_u
            dui = gu[:-1].copy()
            dui[-1] += gu[-1]
            dx.append(dxi)
            du.append(dui)
            dt.append(g * c + cs * use_t)
        return NodeTerms(cost, dx, du, dt if with_dt else None)
    return hook


def case_data(horizon=False, smoothing=False, bounded=False):
    data = problem_dict(phases=2, optimize_duration=True, smoothing=smoothing, bounded=bounded)
    if horizon:
        data["horizon"] = 1.6
    return data


CASES = {
    "durations": dict(),
    "horizon": dict(horizon=True),
    "smoothing-rates": dict(smoothing=True),
    "smoothing-node-controls": dict(smoothing=True, bounded=True),
}


def point(prep, seed):
    """A random w; under a horizon its durations on it (where the layout's
    consistency term, which is not part of J, vanishes with its gradient)."""
    w = random_w(prep, seed=seed)
    lay = prep.layout
    if lay.horizon is not None:
        w[lay.n_controls:] = lay.project(w[lay.n_controls:])[0]
    return w


def complex_step(layout, backend, w, eps=1e-30):
    """dJ/dw, J with the layout's node terms, by the complex step."""
    out = np.empty(w.size)
    for k in range(w.size):
        wc = w.astype(complex)
        wc[k] += 1j * eps
        U, T = layout.split(wc)
        ev = backend.evaluate(U, T, layout.p, gradient=False, node_terms=layout.node_terms)
        out[k] = np.imag(ev.cost) / eps
    return out


def rel(a, b):
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


@pytest.mark.parametrize("name", list(CASES))
def test_gradient_with_node_terms_matches_complex_step_and_numba(name):
    data = case_data(**CASES[name])
    ref = prepared(data, "numpy")
    assert ref.layout.node_controls == (name == "smoothing-node-controls")
    if name == "horizon":
        assert ref.layout.horizon == pytest.approx(1.6)
    hook = make_hook()
    w = point(ref, 5)
    J_plain = ref.layout.cost(w)
    ref.layout.node_terms = hook
    J, g = ref.layout.fun(w)
    ev = ref.layout.evaluate(w, gradient=False)
    U, T = ref.layout.split(w)
    node = hook(ev.states, U, ref.backend.node_times(T), ref.layout.p).cost
    assert node != 0.0 and J == pytest.approx(J_plain + node, rel=1e-13)
    assert ref.layout.cost(w) == pytest.approx(J, rel=1e-14)
    cs = complex_step(ref.layout, ref.backend, w)
    assert rel(g, cs) < 1e-10
    # the node terms move the gradient (the check above would see a dropped seed)
    ref.layout.node_terms = None
    assert rel(ref.layout.fun(w)[1], cs) > 1e-3

    fast = prepared(data, "numba")
    fast.layout.node_terms = hook
    J1, g1 = fast.layout.fun(w)
    assert J1 == pytest.approx(J, rel=1e-12)
    assert rel(g1, g) < 1e-10
    assert fast.layout.cost(w) == pytest.approx(J, rel=1e-12)
    ev1 = fast.layout.evaluate(w, gradient=False)
    assert ev1.cost == pytest.approx(J, rel=1e-12)
    # without the hook the fused sweep runs, as before
    fast.layout.node_terms = None
    assert fast.layout.fun(w)[0] == pytest.approx(J_plain, rel=1e-12)


@pytest.mark.parametrize("part", ["x", "u", "t", "t-none"])
def test_each_seed_alone(part):
    """A hook of the states alone, the controls alone, the node times alone."""
    ref = prepared(case_data(horizon=part == "t"), "numpy")
    hook = make_hook(use_x=part == "x", use_u=part == "u", use_t=part.startswith("t"),
                     with_dt=part != "t-none")
    ref.layout.node_terms = hook
    w = point(ref, 2)
    _, g = ref.layout.fun(w)
    cs = complex_step(ref.layout, ref.backend, w)
    if part == "t-none":
        # dt = None: the node times' explicit derivative is dropped, J still
        # depends on them, and the gradient misses exactly that
        assert rel(g, cs) > 1e-3
    else:
        assert rel(g, cs) < 1e-10


def _corrupt(monkeypatch, seed):
    """A deliberately wrong backend: one kind of seed dropped."""
    if seed == "dx-interior":
        orig = numpy_backend._phase_backward

        def dropped(*args, seed=None):
            if seed is not None:
                seed = seed.copy()
                seed[len(seed) // 2] = 0.0
            return orig(*args, seed=seed)
        monkeypatch.setattr(numpy_backend, "_phase_backward", dropped)
    elif seed == "dx-switch":
        orig = numpy_backend._phase_backward

        def dropped(*args, seed=None):
            if seed is not None:
                seed = seed.copy()
                seed[0] = 0.0  # phase 2's start node: the switch state
            return orig(*args, seed=seed)
        monkeypatch.setattr(numpy_backend, "_phase_backward", dropped)
    elif seed == "du":
        orig = numpy_backend.node_seeds

        def dropped(*args):
            dx, du, dt = orig(*args)
            return dx, [0.0 * d for d in du], dt
        monkeypatch.setattr(numpy_backend, "node_seeds", dropped)
    elif seed == "dt":
        monkeypatch.setattr(numpy_backend, "node_time_adjoints",
                            lambda dt: (np.zeros(len(dt)), np.zeros(len(dt))))


@pytest.mark.parametrize("seed", ["dx-interior", "dx-switch", "du", "dt"])
def test_a_dropped_seed_is_caught(monkeypatch, seed):
    ref = prepared(case_data(), "numpy")
    ref.layout.node_terms = make_hook()
    w = point(ref, 5)
    cs = complex_step(ref.layout, ref.backend, w)
    assert rel(ref.layout.fun(w)[1], cs) < 1e-10
    _corrupt(monkeypatch, seed)
    assert rel(ref.layout.fun(w)[1], cs) > 1e-6


def test_hessp_includes_node_terms():
    """Layout.hessp with a hook: H p against central differences of the exact gradient."""
    ref = prepared(case_data(), "numpy")
    ref.layout.node_terms = make_hook()
    w = random_w(ref, seed=4)
    d = np.random.default_rng(0).standard_normal(w.size)
    Hp = ref.layout.hessp(w, d)
    e = 1e-5
    fd = (ref.layout.fun(w + e * d)[1] - ref.layout.fun(w - e * d)[1]) / (2 * e)
    assert rel(Hp, fd) < 1e-6
    ref.layout.node_terms = None
    assert rel(ref.layout.hessp(w, d), fd) > 1e-3


def test_a_wrongly_sized_seed_is_an_error():
    ref = prepared(case_data(), "numpy")
    good = make_hook()

    def bad(*args):
        t = good(*args)
        t.dx[1] = t.dx[1][:-1]
        return t
    ref.layout.node_terms = bad
    with pytest.raises(ValueError, match="phase 1"):
        ref.layout.fun(random_w(ref))
