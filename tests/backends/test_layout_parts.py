"""The three parts of a Layout: decision vector, duration projection, objective.

References: the packing's own definition (w = controls then optimised
durations, node values u_k = u_0 + Σ h v); central differences for the
consistency term's gradient; and, for the penalty scale, the same problem
written with its point-constraint weight Q multiplied by the scale.
"""

import copy

import numpy as np
import pytest

from tests.helpers import prepared, problem_dict
from mpdopt_cli.backends.decision import DecisionVector
from mpdopt_cli.backends.projection import HorizonProjection
from mpdopt_cli.errors import ProblemError

TWO_TIMED = problem_dict(2, optimize_duration=True)


@pytest.fixture(scope="module")
def timed():
    """Two phases whose durations are optimised, without a fixed horizon."""
    return prepared(TWO_TIMED, "numpy")


def test_decision_vector_packs_controls_then_the_optimised_phases(timed):
    model = timed.compiled
    vec = DecisionVector(model, [3, 2], np.zeros(model.m), durations=[0.5, 0.9])
    assert vec.optimised_phases == [0, 1] and vec.size == 3 + 2 + 2
    U = [np.array([[1.0], [2.0], [3.0]]), np.array([[4.0], [5.0]])]
    w = vec.join(U, np.array([0.6, 0.8]))
    np.testing.assert_array_equal(w, [1, 2, 3, 4, 5, 0.6, 0.8])
    U2, T2 = vec.split(w)
    assert all(np.array_equal(a, b) for a, b in zip(U, U2)) and np.array_equal(T2, [0.6, 0.8])
    flat, T3 = vec.split_flat(w)
    np.testing.assert_array_equal(flat, np.concatenate(U))
    lb, ub = vec.bounds(None, None)
    np.testing.assert_array_equal(lb[5:], [0.1, 0.1])  # the file's duration bounds
    assert np.isinf(lb[:5]).all() and np.isinf(ub[:5]).all()


def test_node_controls_are_the_running_sum_of_the_rates(timed):
    model = timed.compiled
    vec = DecisionVector(model, [3, 2], np.array([0.25]), node_controls=True,
                         durations=[0.6, 0.4])
    V = [np.array([[1.0], [-2.0], [0.5]]), np.array([[3.0], [1.0]])]
    T = np.array([0.6, 0.4])
    w = vec.join(V, T)
    h = np.array([0.2, 0.2, 0.2, 0.2, 0.2])
    np.testing.assert_allclose(w[:5], 0.25 + np.cumsum(np.array([1.0, -2.0, 0.5, 3.0, 1.0]) * h))
    V2, _ = vec.split(w)
    np.testing.assert_allclose(np.concatenate(V2), np.concatenate(V), rtol=1e-12)


def test_the_optimised_phases_are_phase_indices(timed):
    lay = timed.layout
    assert lay.optimised_phases == [0, 1]
    assert not hasattr(lay, "free")  # the former name, which read like a mask


def test_consistency_gradient_matches_central_differences():
    lo, hi = np.array([0.1, 0.2, 0.3]), np.array([1.0, 0.6, 2.0])
    proj = HorizonProjection(2.0, 0.4, lo, hi)  # share 1.6
    z = np.array([1.3, 0.9, 0.1])  # the second clamped at 0.6 and the third at 0.3
    value, grad = proj.consistency(z)
    T, unclipped = proj.project(z)
    assert value > 0 and T.sum() == pytest.approx(1.6, rel=1e-14)
    eps = 1e-6
    fd = [(proj.consistency(z + eps * e)[0] - proj.consistency(z - eps * e)[0]) / (2 * eps)
          for e in np.eye(3)]
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-9)


def test_a_horizon_out_of_reach_of_the_bounds_is_bad_input():
    with pytest.raises(ProblemError) as err:
        HorizonProjection(5.0, 1.0, np.array([0.1, 0.1]), np.array([1.0, 1.0]))
    assert err.value.path == "horizon"


def test_the_penalty_scale_is_the_weight_of_the_point_constraints(timed):
    lay = timed.layout
    w = np.linspace(-0.5, 0.5, lay.size)
    w[-2:] = [0.8, 1.1]
    written = lay.p
    J1 = lay.cost(w)
    heavier = copy.deepcopy(TWO_TIMED)
    for ph in heavier["phases"]:
        ph["point_constraint"]["Q"] = (3.0 * np.array(ph["point_constraint"]["Q"])).tolist()
    J3 = prepared(heavier, "numpy").layout.cost(w)
    try:
        lay.penalty_scale = 3.0
        assert lay.cost(w) == pytest.approx(J3, rel=1e-13) and J3 != pytest.approx(J1)
        assert lay.p[-1] == 3.0 and written[-1] == 1.0  # a vector taken before keeps its scale
        np.testing.assert_array_equal(lay.objective.parameters, written[:-1])
        with pytest.raises(ValueError):
            lay.p = written[:-1]
    finally:
        lay.penalty_scale = 1.0
    assert lay.cost(w) == J1
