"""Penalty continuation: scaled stages, then exactly the problem as written."""

import numpy as np
import pytest

from tests.helpers import prepared, problem_dict, random_w
from mpdopt_cli import solve
from mpdopt_cli.errors import ProblemError
from mpdopt_cli.spec import problem_from_dict


def test_penalty_scale_multiplies_only_the_point_constraints():
    data = problem_dict(phases=2)
    prep = prepared(data)
    w = random_w(prep, seed=2)
    full = prep.layout.evaluate(w, gradient=False)
    # The terminal (Mayer) terms alone: the same problem without point constraints.
    bare = {**data, "phases": [{k: v for k, v in ph.items() if k != "point_constraint"}
                               for ph in data["phases"]]}
    terminal = prepared(bare).layout.evaluate(w, gradient=False).point
    prep.layout.set_penalty_scale(0.25)
    scaled = prep.layout.evaluate(w, gradient=False)
    np.testing.assert_allclose(scaled.point - terminal, 0.25 * (full.point - terminal),
                               rtol=1e-12)
    np.testing.assert_allclose(scaled.running, full.running, rtol=0)


def test_history_is_the_true_cost_and_the_optimum_is_the_problem_as_written():
    data = problem_dict(phases=2)
    data["solver"] = {"max_iter": 3000, "tol": 0.0, "gtol": 1e-9, "backend": "numpy"}
    with_stages = solve(problem_from_dict(data), continuation=[1e-3, 1e-1])
    without = solve(problem_from_dict(data), continuation=[])
    assert with_stages.success and without.success
    assert with_stages.cost_history[-1] == pytest.approx(with_stages.cost, rel=1e-12)
    assert len(with_stages.cost_history) == with_stages.nit + 1
    # The same local optimum of the same J (a gtol stop: J agrees to ~|g|²).
    assert with_stages.cost == pytest.approx(without.cost, rel=1e-9)
    assert "continuation" in with_stages.message


@pytest.mark.parametrize("factors", [[0.5, 0.1], [0.0, 0.1], [1.0], [1e-3, 2.0]])
def test_bad_factors_are_bad_input(factors):
    data = problem_dict(phases=1)
    data["solver"] = {"continuation": factors}
    with pytest.raises(ProblemError, match="continuation"):
        problem_from_dict(data)


def test_max_iter_bounds_all_stages_together():
    data = problem_dict(phases=2)
    data["solver"] = {"max_iter": 5, "tol": 0.0, "gtol": 0.0, "backend": "numpy"}
    res = solve(problem_from_dict(data), continuation=[1e-3, 1e-1])
    assert res.nit == 5 and not res.success
    assert "in 5 iterations" in res.message
