"""How a run ended, for code: ``status`` (a :class:`Status`) and ``cause``.

Code decides on these two, never on the message text: an interrupted solve
is recognised by its cause, an iteration limit reached over several
continuation stages keeps its cause and gets the message of the whole
limit written from the outcome table, not patched.
"""

import numpy as np
import pytest

from tests.helpers import prepared, problem_dict
from mpdopt_cli import api
from mpdopt_cli.optimize import minimize
from mpdopt_cli.optimize.base import OUTCOMES, outcome
from mpdopt_cli.status import Status


def test_every_outcome_has_a_status_member():
    assert [int(s) for s in Status] == [0, 1, 2, 3]
    for key, (status, success, _template) in OUTCOMES.items():
        assert isinstance(status, Status), key
        assert success == (status is Status.CONVERGED), key


def _quadratic(x):
    return float(x @ x), 2.0 * x


@pytest.mark.parametrize("raised, cause", [(StopIteration, "callback"),
                                           (KeyboardInterrupt, "interrupted")])
def test_stopped_from_outside(raised, cause):
    def callback(state):
        raise raised

    res = minimize(_quadratic, np.ones(3), method="lbfgs", callback=callback)
    assert res.status is Status.STOPPED and res.cause == cause and not res.success


def test_converged_and_limit_causes():
    res = minimize(_quadratic, np.ones(3), method="lbfgs")
    assert res.status is Status.CONVERGED and res.cause in {"gtol", "gtol_scaled", "stationary"}
    def rosenbrock(x):
        a, b = x
        return (float(100 * (b - a * a) ** 2 + (1 - a) ** 2),
                np.array([-400 * a * (b - a * a) - 2 * (1 - a), 200 * (b - a * a)]))

    res = minimize(rosenbrock, np.array([-1.2, 1.0]), method="sd", max_iter=2, gtol=0.0,
                   tol=0.0)
    assert res.status is Status.MAX_ITER and res.cause == "max_iter"


def test_a_solve_carries_status_and_cause_and_the_whole_limit():
    data = problem_dict(phases=2)
    data["solver"] = {"max_iter": 5, "tol": 0.0, "gtol": 0.0, "backend": "numpy",
                      "method": "lbfgs", "continuation": [1e-3, 1e-1]}
    prep = prepared(data)
    res = api.solve(prep)
    assert res.nit == 5 and res.status is Status.MAX_ITER and res.cause == "max_iter"
    # the limit counted over all stages, written from the table (not the last stage's 5 - k)
    assert res.message.startswith(outcome("max_iter", max_iter=5)[2])


def test_read_back_status_is_the_enum(tmp_path):
    data = problem_dict(phases=1)
    data["solver"] = {"max_iter": 3, "backend": "numpy", "method": "lbfgs"}
    res = api.solve(prepared(data))
    folder = api.write_results(res, tmp_path / "out", figures=False)
    back = api.read_results(folder)
    assert back.status is Status(int(res.status)) and isinstance(back.status, Status)
