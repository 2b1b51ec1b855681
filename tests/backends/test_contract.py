"""The backend contract of backends/base.py: declared with defaults, kept by every backend.

References: a backend's own evaluation (J, dJ/dU, dJ/dT of :meth:`evaluate`)
for its fast path, and the complex step of J (exact to round-off, no
adjoint involved) for every backend that declares ``complex_ok``.
"""

from contextlib import AbstractContextManager

import numpy as np
import pytest

from tests.helpers import prepared, problem_dict
from mpdopt_cli.backends import (BACKENDS, Backend, Layout, NumpyBackend, backend_class, lockstep,
                                 make_backend)
from mpdopt_cli.backends.lockstep import LockstepBackend

#: Attributes every backend has, beside ``evaluate``, ``cost`` and ``restarted``:
#: each either a callable or None.
OPTIONAL_CALLABLES = ("cost_and_gradient", "stagewise")


@pytest.fixture(scope="module")
def small():
    """A two-phase problem on the numpy reference (its model is shared by the tests)."""
    return prepared(problem_dict(2), "numpy")


class _Minimal(Backend):
    """A backend that implements the one abstract method and nothing else."""

    name = "minimal"

    def __init__(self, model) -> None:
        super().__init__(model)
        self._inner = NumpyBackend(model)

    def evaluate(self, controls, durations, p=None, *, gradient=True, node_terms=None):
        return self._inner.evaluate(controls, durations, p, gradient=gradient,
                                    node_terms=node_terms)


@pytest.mark.parametrize("name", sorted(BACKENDS))
def test_every_registered_backend_is_a_backend_and_declares_the_contract(name):
    cls = backend_class(name)
    assert issubclass(cls, Backend) and cls.name == name
    assert isinstance(cls.complex_ok, bool)
    assert isinstance(cls.compile_time, float)
    for attr in OPTIONAL_CALLABLES:
        value = getattr(cls, attr)
        assert value is None or callable(value), attr
    assert callable(cls.member) and callable(cls.cost) and callable(cls.restarted)


def test_a_minimal_backend_gets_the_declared_defaults(small):
    b = _Minimal(small.compiled)
    assert (b.complex_ok, b.cost_and_gradient, b.module, b.cold) == (False, None, None, None)
    # ddp's kernels by default: the model's compiled ones (Backend.stagewise)
    assert type(b).stagewise is Backend.stagewise
    assert b.compile_time == 0.0
    with b.member() as inside:  # a context that does nothing
        assert inside is b
    assert b.shared == {} and b.t0 == 0.0 and b.steps == [6, 7]
    np.testing.assert_array_equal(b.x0, small.backend.x0)


def test_a_layout_reads_the_defaults_evaluate_path_and_numpy_reference(small):
    lay = Layout(_Minimal(small.compiled))
    ref = small.layout
    w = np.linspace(-0.4, 0.6, lay.size)
    J, g = lay.fun(w)
    J0, g0 = ref.fun(w)
    assert J == J0 and np.array_equal(g, g0)  # the same sweep, through evaluate
    assert lay.cost(w) == ref.cost(w)
    # not complex_ok: the complex step runs on a numpy reference of its own
    assert type(lay.reference) is NumpyBackend and lay.reference is not lay.backend
    q = np.cos(np.arange(lay.size))
    np.testing.assert_allclose(lay.hessp(w, q), ref.hessp(w, q), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", ["numpy", "tape"])
def test_instances_keep_what_they_declare(name, small):
    backend = make_backend(name, small.compiled, batch=None)
    assert isinstance(backend, Backend) and isinstance(backend.member(), AbstractContextManager)
    model = small.compiled
    assert backend.x0.shape == (model.n,) and backend.steps == [6, 7] and backend.t0 == 0.0
    lay = Layout(backend)
    w = np.linspace(-0.3, 0.5, lay.size)
    U, T = lay.split(w)
    ev = backend.evaluate(U, T, lay.p, gradient=True)
    if backend.cost_and_gradient is not None:  # same J and gradient, one array of inputs
        J, gU, gT = backend.cost_and_gradient(np.concatenate(U), T, lay.p)
        assert J == pytest.approx(ev.cost, rel=1e-13)
        np.testing.assert_allclose(gU, np.concatenate(ev.grad_u), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(gT, ev.grad_T, rtol=1e-12, atol=1e-14)
    if backend.complex_ok:  # the complex step of J is dJ/dw, without the adjoint
        g = lay.gradient_vector(ev, w)
        for k in (0, 5, lay.size - 1):
            wc = w.astype(complex)
            wc[k] += 1e-30j
            Uc, Tc = lay.split(wc)
            assert np.imag(backend.evaluate(Uc, Tc, lay.p, gradient=False).cost) / 1e-30 == \
                pytest.approx(g[k], rel=1e-10, abs=1e-13)


def test_the_lockstep_session_is_passed_explicitly(small):
    model = small.compiled
    mine = lockstep.Session()
    member = make_backend("numpy", model, batch=mine)  # no session block needed
    assert isinstance(member, LockstepBackend) and member.group in mine.groups.values()
    with lockstep.session() as block:
        assert type(make_backend("numpy", model, batch=None)) is NumpyBackend
        other = make_backend("numpy", model, batch=mine)
        assert other.group is member.group and not block.groups
        # nothing global: inside a session block a backend given none is its own
        assert type(make_backend("numpy", model)) is NumpyBackend and not block.groups
    # the other backends never batch
    assert type(make_backend("tape", model, batch=mine)).__name__ == "TapeBackend"
    assert type(make_backend("numpy", model)) is NumpyBackend  # outside any block
