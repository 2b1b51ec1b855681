"""ddp's duration step where the durations under a horizon are held at their bounds.

There dT/dz is 0 and the Newton step in z is round-off (~1e-16, from the
consistency term's gradient); the projection's first breakpoint along it
(``_Durations.reach``) was then taken at z itself, no step length was
tried, and ddp ended with "line search failed" (measured on a variant of
rover-upright-liftoff in ``bench/robustness.py``: J 2.4e5, projected
gradient 6.5e3, where the same solve from the file's path converges at
J 38.046).  Reference: the projection itself, ``Layout.project``.
"""

from pathlib import Path

import numpy as np
import pytest

from mpdopt_cli import prepare
from mpdopt_cli.api import decision_bounds
from mpdopt_cli.ddp.method import _Durations
from mpdopt_cli.spec.load import problem_from_dict, read_file

SWITCHTIME = Path(__file__).resolve().parents[2] / "problems" / "switched-linear-switchtime.toml"


@pytest.fixture(scope="module")
def durations():
    data = read_file(SWITCHTIME)
    data["solver"]["backend"] = "numpy"
    prep = prepare(problem_from_dict(data, file=SWITCHTIME))
    dur = _Durations(prep.layout, decision_bounds(prep))
    return prep.layout, dur


def test_round_off_step_reaches_no_breakpoint(durations):
    layout, dur = durations
    z = np.array([dur.hi[0], dur.lo[1]])  # 1.95 + 0.05: the horizon, both at a bound
    dur.sharing = np.array([False, True])  # the second moves with z, alone: dT/dz = 0
    dz = np.array([2.2e-16, 4.4e-16])  # the Newton step's round-off
    assert dur.reach(z, dz) == 1.0
    # independent: the projection does not move over the whole step
    T0, _ = layout.project(z)
    T1, _ = layout.project(z + dz)
    assert np.max(np.abs(T1 - T0)) < 1e-12


def test_a_real_breakpoint_still_limits_the_step(durations):
    layout, dur = durations
    z = np.array([1.0, 1.0])
    dur.sharing = np.array([True, True])
    dz = np.array([2.0, -2.0])  # the second duration reaches its lower bound 0.05 at 0.475
    t = dur.reach(z, dz)
    assert t == pytest.approx(0.475)
    T, _ = layout.project(z + t * dz)
    assert T[1] == pytest.approx(dur.lo[1])
