"""The stagewise Newton method stops by the shared rule (``solver.stop``).

By default success means first-order stationary: the projected gradient's
inf-norm below gtol x max(1, its value at the start), or no decrease left
above the round-off of J; a small decrease alone is not convergence.  The
paper's decrease test is there with ``stop = "decrease"``.  The reference
optimum is L-BFGS's on the same problem (a different method, stopped by its
gradient), the gradient at the end the adjoint sweep's (``layout.fun``).
"""

import re

import numpy as np
import pytest

from tests.helpers import prepared, problem_dict
from mpdopt_cli import solve
from mpdopt_cli.optimize import minimize


def _problem(**solver):
    data = problem_dict(2)
    data["solver"] = {"max_iter": 500, **solver}
    return prepared(data)


@pytest.fixture(scope="module")
def reference():
    """J at the optimum, by L-BFGS to a gradient of 1e-10."""
    res = solve(_problem(tol=0.0, gtol=1e-10, max_iter=5000), method="lbfgs",
                continuation=[])
    assert res.success, res.message
    return res.cost


def _gnorm(prep, w):
    return float(np.max(np.abs(prep.layout.fun(w)[1])))


def test_a_small_decrease_is_not_convergence(reference):
    # tol = 1e-2 is far above the decrease of the last Newton steps: the old
    # test J_k - J_{k+1} < tol stopped there with the gradient still large.
    prep = _problem(tol=1e-2, gtol=1e-9)
    g0 = _gnorm(prep, np.zeros(prep.layout.size))
    res = solve(prep, method="ddp", continuation=[])
    assert res.success and res.message.startswith("converged: projected gradient"), \
        res.message
    assert _gnorm(prep, res.w) < 1e-9 * max(1.0, g0)
    assert res.cost == pytest.approx(reference, rel=1e-10)


def test_the_decrease_test_on_request(reference):
    prep = _problem(tol=1e-2, gtol=1e-9, stop="decrease")
    res = solve(prep, method="ddp", continuation=[])
    m = re.match(r"converged: cost decrease (\S+) < tol 0\.01", res.message)
    assert res.success and m, res.message
    decrease = res.cost_history[-2] - res.cost_history[-1]
    assert 0 <= decrease < 1e-2
    # stopped early: further from the optimum than the stationary run
    assert res.cost - reference > 1e-10 * abs(reference)


def test_no_gradient_test_ends_at_round_off(reference):
    """gtol = tol = 0: the run goes on until no rollout lowers J and the
    Newton model predicts less than round-off -- a success, at the optimum."""
    prep = _problem(tol=0.0, gtol=0.0)
    res = solve(prep, method="ddp", continuation=[])
    assert res.success and res.message.startswith("converged: no further decrease"), \
        res.message
    assert res.cost == pytest.approx(reference, rel=1e-12)
    assert _gnorm(prep, res.w) < 1e-9


def test_stop_is_a_named_parameter():
    prep = _problem()
    w0 = np.zeros(prep.layout.size)
    with pytest.raises(ValueError, match="unknown stop 'bogus'"):
        minimize(prep.layout, w0, method="ddp", stop="bogus")
