"""A finite start where the rollout of the initial guess is not finite (mpdopt_cli/start.py).

The problem: x' = u in a calm phase, then x' = x² + u, whose solution from
x = 1 at u = 0 blows up one second into that phase (x = 1/(1 - t)), both
durations optimised under a 2.5 s horizon.  The guess (1.0 s + 1.5 s) has
no finite J; shortening the runaway phase (the time moved to the calm one)
gives one.  Reference: the same discrete J (section 2 of docs/format.md),
written here in numpy and minimised by scipy over the controls on a grid of
durations.
"""

import numpy as np
import pytest
from scipy.optimize import minimize

from mpdopt_cli import prepare, solve
from mpdopt_cli.spec.load import problem_from_dict
from mpdopt_cli.start import finite_start, shortened

HORIZON = 2.5
STEPS = 10
Q_END = 100.0


def runaway(horizon: float | None = HORIZON, runaway_duration: float = 1.5,
            optimize: bool = True) -> dict:
    phases = [
        {"name": "calm", "duration": HORIZON - runaway_duration, "steps": STEPS,
         "optimize_duration": optimize, "duration_bounds": [0.5, 2.3],
         "dynamics": {"x": "u"}, "cost": {"Qu": 1.0}},
        {"name": "runaway", "duration": runaway_duration, "steps": STEPS,
         "optimize_duration": optimize, "duration_bounds": [0.2, 2.0],
         "dynamics": {"x": "x**2 + u"}, "cost": {"Qx": 1.0, "Qu": 1.0},
         "point_constraint": {"f": ["x"], "Q": Q_END}},
    ]
    data = {"name": "runaway", "states": ["x"], "controls": ["u"], "initial": {"x": 1.0},
            "phases": phases,
            "solver": {"backend": "tape", "max_iter": 500, "tol": 1e-14, "gtol": 1e-10}}
    if horizon is not None and optimize:
        data["horizon"] = horizon
    return data


@pytest.fixture(scope="module")
def prep():
    return prepare(problem_from_dict(runaway()))


def reference_cost(u: np.ndarray, T: tuple[float, float]) -> float:
    """J of section 2: one classical RK4 step of [x; q] per control, then ½ Q x(T)²."""
    x, q = 1.0, 0.0
    for phase, (Ti, us) in enumerate(zip(T, (u[:STEPS], u[STEPS:]))):
        h = Ti / STEPS

        def rhs(x, v, phase=phase):
            if phase == 0:
                return v, 0.5 * v * v
            return x * x + v, 0.5 * x * x + 0.5 * v * v

        for v in us:
            k1 = rhs(x, v)
            k2 = rhs(x + 0.5 * h * k1[0], v)
            k3 = rhs(x + 0.5 * h * k2[0], v)
            k4 = rhs(x + h * k3[0], v)
            x, q = (x + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0]),
                    q + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1]))
    return q + 0.5 * Q_END * x * x


def reference_minimum(T: tuple[float, float]) -> float:
    """The least J over the controls at the durations T (scipy's BFGS from u = 0)."""
    out = minimize(reference_cost, np.zeros(2 * STEPS), args=(T,), method="BFGS",
                   options={"gtol": 1e-10})
    return float(out.fun)


def test_the_guess_has_no_finite_cost(prep):
    w0 = prep.layout.initial()
    with np.errstate(all="ignore"):
        assert not np.isfinite(prep.layout.cost(w0))
    assert prep.layout.evaluate(w0, gradient=False).failure["phase"] == "runaway"


def test_the_runaway_phase_is_shortened_on_the_horizon(prep):
    layout = prep.layout
    w0 = layout.initial()
    found = finite_start(prep, w0)
    assert found is not None
    w, note = found.w, found.note
    assert found.rule == "shortened" and found.nit == 0
    U, T = layout.split(w)
    assert np.isfinite(layout.cost(w))
    assert all(np.array_equal(u, np.zeros_like(u)) for u in U)  # the controls stay the guess
    assert T.sum() == pytest.approx(HORIZON, abs=1e-12)
    assert 0.2 <= T[1] < 1.5 and 1.0 < T[0] <= 2.3
    # the least J of the eight shares of the way to the lower bound
    shares = []
    for s in np.arange(1, 9) / 8:
        Tb = 0.2 + (1 - s) * (1.5 - 0.2)
        Ts = (HORIZON - Tb, Tb)
        with np.errstate(all="ignore"):
            shares.append((reference_cost(np.zeros(2 * STEPS), Ts), Ts))
    finite = [s for s in shares if np.isfinite(s[0])]
    best = min(finite, key=lambda s: s[0])
    assert T == pytest.approx(best[1], abs=1e-12)
    assert layout.cost(w) == pytest.approx(best[0], rel=1e-12)
    assert "runaway" in note and "shortened" in note and "calm" in note


def test_the_solve_from_it_reaches_the_minimum(prep):
    w = finite_start(prep, prep.layout.initial()).w
    res = solve(prep, init=w)
    assert res.success, res.message
    # the runaway phase at its lower bound: each shorter second of it costs
    # more than the calm phase saves (the reference on a grid of durations)
    grid = {Tb: reference_minimum((HORIZON - Tb, Tb)) for Tb in (0.2, 0.25, 0.3)}
    assert min(grid, key=grid.get) == 0.2
    assert res.durations == pytest.approx([HORIZON - 0.2, 0.2], abs=1e-9)
    assert res.cost == pytest.approx(grid[0.2], rel=1e-8)


def test_a_finite_guess_is_not_touched():
    prep = prepare(problem_from_dict(runaway(runaway_duration=0.5)))
    w0 = prep.layout.initial()
    assert np.isfinite(prep.layout.cost(w0))
    assert finite_start(prep, w0) is None


@pytest.fixture(scope="module")
def fixed():
    """The runaway with both durations fixed (1.0 s + 1.5 s): no duration to shorten."""
    return prepare(problem_from_dict(runaway(optimize=False)))


def test_a_fixed_duration_is_not_shortened(fixed):
    w0 = fixed.layout.initial()
    with np.errstate(all="ignore"):
        assert not np.isfinite(fixed.layout.cost(w0))
    assert shortened(fixed.layout, w0, 1) is None


def test_a_fixed_duration_starts_from_a_solved_prefix(fixed):
    layout = fixed.layout
    w0 = layout.initial()
    start = finite_start(fixed, w0)
    assert start.rule == "prefix" and start.nit > 0
    w, note = start.w, start.note
    U, T = layout.split(w)
    assert np.array_equal(T, layout.split(w0)[1])
    # the guess's rollout fails at node 9 of the runaway phase: a prefix of 4 steps,
    # solved, then the rest of the phase at u = 0
    assert "first 4 of 10 steps" in note
    assert np.array_equal(U[1][4:], np.zeros((STEPS - 4, 1)))
    J = reference_cost(w[:2 * STEPS], (1.0, 1.5))
    assert np.isfinite(J) and layout.cost(w) == pytest.approx(J, rel=1e-12)
    # the solve from it reaches the minimum scipy finds, from it and from a start
    # of its own (x driven to 0 over the calm phase: u = -1 there)
    res = solve(fixed, init=w)
    assert res.success, res.message
    assert res.cost < layout.cost(w)
    own = np.concatenate([-np.ones(STEPS), np.zeros(STEPS)])
    for start in (w[:2 * STEPS], own):
        ref = minimize(reference_cost, start, args=((1.0, 1.5),), method="BFGS",
                       options={"gtol": 1e-10})
        assert res.cost == pytest.approx(ref.fun, rel=1e-8)


def test_without_a_horizon_only_the_failing_phase_moves():
    prep = prepare(problem_from_dict(runaway(horizon=None)))
    layout = prep.layout
    w0 = layout.initial()
    w, note = finite_start(prep, w0)[:2]
    T0, T = layout.split(w0)[1], layout.split(w)[1]
    assert T[0] == T0[0] and T[1] < T0[1]
    assert np.isfinite(layout.cost(w))
    assert "moved" not in note


def test_the_default_replaces_a_start_that_is_not_finite(prep, fixed):
    """Through api.solve: the default begins at the replaced start and says so
    (message and summary), a method asked by name still refuses the guess."""
    for p, rule, J in ((prep, "shortened", 0.199628399559169),
                       (fixed, "prefix", 0.292284933034774)):
        res = solve(p)
        assert res.success, res.message
        assert res.start["rule"] == rule and "started instead" in res.message
        assert res.summary()["start"]["rule"] == rule
        assert res.cost == pytest.approx(J, rel=1e-9)
    assert solve(fixed, method="lbfgs").cause == "trajectory_not_finite"
