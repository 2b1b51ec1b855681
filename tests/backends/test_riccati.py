"""The small dense routines of the stagewise Newton step, against numpy."""

import numpy as np
import pytest

from mpdopt_cli.ddp.riccati import shifted_newton_step

D0, DMIN, DMAX = 1e-4, 1e-20, 1e40
#: Ipopt's schedule, written out independently of the method's table
SCHEDULE = (D0, DMIN, DMAX, 100.0, 8.0, 3.0)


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
    delta = shifted_newton_step(M, r, last, SCHEDULE, dz)
    assert delta == _schedule(M, last)
    assert (delta == 0.0) == (shift == 0.0)
    ref = -np.linalg.solve(M + delta * np.eye(3), r)
    assert np.max(np.abs(dz - ref)) <= 1e-12 * np.max(np.abs(ref))


def test_shifted_newton_step_refuses_a_matrix_that_is_not_finite():
    M = np.array([[np.nan, 0.0], [0.0, 1.0]])
    assert shifted_newton_step(M, np.ones(2), 0.0, SCHEDULE, np.empty(2)) == -1.0


@pytest.mark.parametrize("n, m", [(4, 1), (3, 2)])
def test_sized_riccati_is_the_generic_recursion(n, m):
    """The copy compiled for one size does the generic code's arithmetic:
    the same gains and model change to the last bit, bounds held alike, and
    the same refusal of a model that is not positive definite."""
    from mpdopt_cli.ddp.riccati import riccati, sized_riccati

    rng = np.random.default_rng(n + m)
    K = 30
    A = np.eye(n) + 0.1 * rng.standard_normal((K, n, n))
    B = rng.standard_normal((K, n, m))
    H = np.empty((K, n + m, n + m))
    for k in range(K):
        G = rng.standard_normal((n + m, n + m))
        H[k] = G @ G.T
    gu, g_aug = rng.standard_normal((K, m)), 0.1 * rng.standard_normal((K, n))
    lo, hi = np.full(m, -1.0), np.full(m, 1.0)
    U = rng.uniform(-1.0, 1.0, (K, m))
    U[::4, 0] = 1.0  # at the upper bound: held where the gradient pushes up
    fast = sized_riccati(n, m)
    for delta, Hk in ((0.0, H), (0.5, H), (0.0, H - 50.0 * np.eye(n + m))):
        outs = []
        for f in (riccati, fast):
            buf = (np.zeros((K, m)), np.zeros((K, m, n)), np.zeros((n, n)), np.zeros(n))
            outs.append((f(A, B, Hk, gu, g_aug, delta, U, lo, hi, *buf), buf))
        (r0, b0), (r1, b1) = outs
        assert r0 == r1
        for a, b in zip(b0, b1):
            np.testing.assert_array_equal(a, b)
    assert not outs[0][0][0]  # the last model (H - 50 I) is indefinite: refused by both
