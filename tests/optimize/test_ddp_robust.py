"""The default method on rover variants with several local minima.

Two variants of ``problems/rover-upright.toml`` (other physical parameters
and point weights, drawn by ``bench/robustness.py``) on which the penalty
continuation [1e-4, 1e-2] leads ddp into a worse local minimum: one where
L-BFGS from the same zero start ends lower, one where CasADi + Ipopt on the
same discrete problem (``bench/casadi_ref.py``) finds J = 436.500247 and both
single-shooting methods along that path stop at 1061.06.  The default
(``auto``) must reach the lower J.

The point weights are compiled into the kernels, the parameters are not:
each variant's weight Q enters as a parameter s = sqrt(Q / Q_file) scaling
the point constraint's f under the file's weight Q_file, which is the same
J (Q_file (s f)² = Q f²), so the two variants share one compiled model.
"""

import math
import tomllib
from pathlib import Path

import pytest

from mpdopt_cli import prepare, solve
from mpdopt_cli.spec import problem_from_dict

ROVER = Path(__file__).resolve().parents[2] / "problems" / "rover-upright.toml"


def _variant(params: dict, q_switch: float, q_end: float):
    data = tomllib.loads(ROVER.read_text())
    data["parameters"].update(params)
    for phase, name, q in zip(data["phases"], ("s_switch", "s_end"), (q_switch, q_end)):
        point = phase["point_constraint"]
        data["parameters"][name] = math.sqrt(q / point["Q"])
        point["f"] = [f"{name}*({f})" for f in point["f"]]
    return prepare(problem_from_dict(data, file=str(ROVER)), backend="numba")


@pytest.fixture(scope="module")
def rover_lbfgs_lower():
    return _variant(dict(g=19.1184, rw=0.0614925, Mw=2.66961, Jw=0.00107121, Mp=0.20462,
                         L=0.0452939, k=0.393147, R=2.46239), 148187.0, 30863.7)


@pytest.fixture(scope="module")
def rover_ipopt_lower():
    return _variant(dict(g=15.5444, rw=0.0722909, Mw=1.36642, Jw=0.000315512, Mp=1.1524,
                         L=0.0942473, k=0.11342, R=3.40449), 502194.0, 92357.0)


def test_default_reaches_lbfgs(rover_lbfgs_lower):
    default = solve(rover_lbfgs_lower)
    lbfgs = solve(rover_lbfgs_lower, method="lbfgs")
    assert default.method == "ddp" and default.success
    assert default.cost <= lbfgs.cost + 1e-6 * abs(lbfgs.cost)


def test_default_reaches_ipopt(rover_ipopt_lower):
    default = solve(rover_ipopt_lower)
    assert default.success
    # CasADi + Ipopt (multiple shooting, exact Hessian, tol 1e-10) on the
    # same discrete J, from u = 0 with the node states of its simulation:
    # 436.500246909992 (bench/robustness.py's ipopt column for these values)
    assert default.cost == pytest.approx(436.500246909992, rel=1e-6)


def test_named_method_takes_one_path(rover_ipopt_lower):
    """Only the default runs a second continuation path; ddp by name is the
    method alone (and here stops in the other minimum, far above)."""
    ddp = solve(rover_ipopt_lower, method="ddp")
    assert "other continuation path" not in ddp.message
    assert ddp.cost > 2 * 436.500247
