"""The small dense routines of the stagewise Newton step, against numpy."""

import numpy as np
import pytest

from mpdopt_cli.backends.riccati import shifted_newton_step

D0, DMIN, DMAX = 1e-4, 1e-20, 1e40


def _schedule(M, last):
    """The first δ of the inertia schedule for which numpy's Cholesky succeeds."""
    delta, eye = 0.0, np.eye(len(M))
    while True:
        try:
            np.linalg.cholesky(M + delta * eye)
            return delta
        except np.linalg.LinAlgError:
            if delta == 0.0:
                delta = D0 if last == 0.0 else max(DMIN, last / 3.0)
            else:
                delta *= 100.0 if last == 0.0 else 8.0


@pytest.mark.parametrize("last", [0.0, 0.3])
@pytest.mark.parametrize("shift", [0.0, -0.5, -40.0])
def test_shifted_newton_step_is_numpy_solve_with_the_schedule(shift, last):
    """δ = 0 on a positive definite M, else the schedule's first δ that makes
    M + δI positive definite; dz = -(M + δI)⁻¹r to round-off (1e-12 relative
    on a matrix of condition ~1e2)."""
    rng = np.random.default_rng(7)
    Q = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    M = Q @ np.diag([0.3, 2.0, 9.0]) @ Q.T + shift * np.eye(3)
    r = rng.standard_normal(3)
    dz = np.empty(3)
    delta = shifted_newton_step(M, r, last, D0, DMIN, DMAX, dz)
    assert delta == _schedule(M, last)
    assert (delta == 0.0) == (shift == 0.0)
    ref = -np.linalg.solve(M + delta * np.eye(3), r)
    assert np.max(np.abs(dz - ref)) <= 1e-12 * np.max(np.abs(ref))


def test_shifted_newton_step_refuses_a_matrix_that_is_not_finite():
    M = np.array([[np.nan, 0.0], [0.0, 1.0]])
    assert shifted_newton_step(M, np.ones(2), 0.0, D0, DMIN, DMAX, np.empty(2)) == -1.0
