"""The projection of the durations onto {Σ T = horizon, lo ≤ T ≤ hi}.

References: the defining properties (sum, bounds, and z - T equal on the free
components, which is what makes it the Euclidean projection), and, for the
Python-float path taken with few durations, the numpy path bit for bit.
"""

import numpy as np
import pytest

from mpdopt_cli.backends import projection as layout


def _cases(count=400, seed=0):
    rng = np.random.default_rng(seed)
    for trial in range(count):
        k = int(rng.integers(1, 8))
        lo = rng.uniform(0.05, 0.5, k)
        hi = lo + rng.uniform(0.1, 3.0, k)
        total = float(rng.uniform(lo.sum(), hi.sum()))
        z = rng.uniform(-1.0, 4.0, k)
        if trial % 4 == 0:
            z[0] = hi[0]  # on a bound exactly
        yield z, total, lo, hi


@pytest.mark.parametrize("few", [True, False])
def test_projection_properties(few, monkeypatch):
    if not few:
        monkeypatch.setattr(layout, "_FEW", 0)
    for z, total, lo, hi in _cases():
        T, free = layout.project_durations(z, total, lo, hi)
        assert T.sum() == pytest.approx(total, rel=1e-12)
        assert np.all(T >= lo - 1e-12) and np.all(T <= hi + 1e-12)
        if free.any():  # one shift τ = z - T on every free component
            tau = z[free] - T[free]
            assert np.ptp(tau) <= 1e-12 * max(1.0, np.abs(z).max())


def test_few_durations_take_the_numpy_arithmetic(monkeypatch):
    for z, total, lo, hi in _cases(seed=1):
        fast = layout._project_few(z, total, lo, hi)
        monkeypatch.setattr(layout, "_FEW", 0)
        ref = layout.project_durations(z, total, lo, hi)
        monkeypatch.setattr(layout, "_FEW", 8)
        np.testing.assert_array_equal(fast[0], ref[0])
        np.testing.assert_array_equal(fast[1], ref[1])
