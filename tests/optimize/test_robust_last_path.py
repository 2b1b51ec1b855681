"""The default method where every continuation path ends at the iteration limit.

Its last path is the problem as written (``api.LAST_PATH``): where the path
of the least J is no minimum, a solve without continuation may still
converge.  Measured on a rover variant (``bench/robustness.py``, variant 8
of rover-upright): all three paths crawl to the limit of 10000 iterations,
the problem as written converges.  The cheap case here is the pendulum
swing-up with the continuation [1e-4, 1e-2] and an iteration limit of 25:
its three paths need 39, 34 and 29 ddp iterations, the problem as written
23.  Reference: L-BFGS on the same discrete J (1629 iterations from the same
start, converged): J = 2.035555957162245.
"""

from pathlib import Path

import pytest

from mpdopt_cli import prepare, solve
from mpdopt_cli.spec.load import problem_from_dict, read_file
from mpdopt_cli.status import Status

PENDULUM = Path(__file__).resolve().parents[2] / "problems" / "pendulum-swingup.toml"
LBFGS_J = 2.035555957162245


@pytest.fixture(scope="module")
def pendulum():
    data = read_file(PENDULUM)
    data["solver"]["continuation"] = [1e-4, 1e-2]
    return prepare(problem_from_dict(data, file=PENDULUM))


def test_paths_at_the_limit_end_with_the_problem_as_written(pendulum):
    res = solve(pendulum, max_iter=25)
    assert res.status == Status.CONVERGED, res.message
    assert res.success and res.method == "ddp"
    assert res.cost == pytest.approx(LBFGS_J, rel=1e-9)
    assert res.nit <= 25
    assert "after penalty continuation" not in res.message  # the path kept: none
    assert res.message.count("J = ") == 3  # the three paths that reached the limit


def test_a_converged_path_runs_no_last_path(pendulum):
    # within the limit, the file's path and the second one converge to one J:
    # no third path, no last path
    res = solve(pendulum, max_iter=100)
    assert res.status == Status.CONVERGED, res.message
    assert res.cost == pytest.approx(LBFGS_J, rel=1e-9)
    assert res.message.count("J = ") == 1, res.message


def test_nothing_converges_within_the_limit(pendulum):
    # 20 iterations: the problem as written needs 23; the least J of the four
    # paths, still at the limit
    res = solve(pendulum, max_iter=20)
    assert res.status == Status.MAX_ITER, res.message
    assert res.message.count("J = ") == 3
    assert res.cost > LBFGS_J
