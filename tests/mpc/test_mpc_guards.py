"""The plant through a guard (section 7 in a closed loop): the crossing and the reset."""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np
import pytest

from mpdopt_cli import api
from mpdopt_cli.mpc.plant import Plant
from mpdopt_cli.spec import load_problem

G, E, H = 9.81, 0.8, 1.0


def ball_text(integrator: str = "dop853", plant: str = "") -> str:
    """A ball dropped from H = 1 m (no control acts on it here), bouncing once with e = 0.8."""
    return f'''name = "ball"
states = ["y", "vy"]
controls = ["uy"]
[parameters]
g = {G}
e = {E}
[initial]
y = {H}
vy = 0
[[phases]]
name = "flight"
duration = 0.45
duration_bounds = [0.1, 1.5]
steps = 9
guard = "y"
[phases.dynamics]
y = "vy"
vy = "uy - g"
[phases.cost]
Qu = 1.0
[[phases]]
name = "after-bounce"
duration = 0.5
steps = 10
[phases.reset]
vy = "-e*vy"
[phases.dynamics]
y = "vy"
vy = "uy - g"
[phases.cost]
Qu = 1.0
[solver]
method = "lbfgs"
backend = "numpy"
[mpc]
sample_time = 0.05
[mpc.plant]
integrator = "{integrator}"
{plant}
'''


def _plant(integrator: str, plant: str = "") -> Plant:
    folder = Path(tempfile.mkdtemp(prefix="mpdopt-mpc-guard-"))
    path = folder / "ball.toml"
    path.write_text(ball_text(integrator, plant), encoding="utf-8")
    problem = load_problem(path)
    return Plant(api.prepare(problem), problem)


def _drop(plant: Plant, h: float) -> tuple[float, np.ndarray, np.ndarray]:
    """Hold u = 0 on steps of h until the guard ends the flight: (t*, x-, x+)."""
    x, t, u = plant.x0.copy(), 0.0, np.zeros(1)
    for _ in range(1000):
        x, _dq, hit = plant.advance_guarded(x, u, t, h, 0)
        if hit is not None:
            return hit, x, plant.reset(x, hit, 1)
        t += h
    raise AssertionError("the guard never fired")


def test_dop853_event_is_the_closed_form_impact():
    # free fall y = H - g t²/2 reaches 0 at t* = sqrt(2H/g) with vy = -g t*;
    # the reset gives +e g t*. The steps (0.05 s) do not hit t*: the event does.
    plant = _plant("dop853")
    t_star = math.sqrt(2 * H / G)
    hit, x_minus, x_plus = _drop(plant, 0.05)
    assert hit == pytest.approx(t_star, abs=1e-8)
    np.testing.assert_allclose(x_minus, [0.0, -G * t_star], atol=1e-8)
    np.testing.assert_allclose(x_plus, [0.0, E * G * t_star], atol=1e-8)


def test_rk4_crossing_is_exact_for_a_parabola():
    # RK4 is exact on a quadratic in t, so its sub-step crossing is t* itself
    # (brentq's tolerance), whatever the step.
    plant = _plant("rk4")
    t_star = math.sqrt(2 * H / G)
    hit, x_minus, x_plus = _drop(plant, 0.05)
    assert hit == pytest.approx(t_star, abs=1e-10)
    np.testing.assert_allclose(x_plus, [0.0, E * G * t_star], atol=1e-9)


def test_the_plant_uses_its_own_parameters_at_the_bounce():
    # a mismatched plant (g = 9.0, e = 0.7) bounces at its own time, with its own e
    plant = _plant("dop853", "parameters = { g = 9.0, e = 0.7 }")
    t_star = math.sqrt(2 * H / 9.0)
    hit, _x_minus, x_plus = _drop(plant, 0.05)
    assert hit == pytest.approx(t_star, abs=1e-8)
    assert x_plus[1] == pytest.approx(0.7 * 9.0 * t_star, abs=1e-8)


def test_an_unguarded_phase_runs_its_whole_step():
    plant = _plant("dop853")
    x, _dq, hit = plant.advance_guarded(np.array([0.0, 3.0]), np.zeros(1), 0.5, 0.1, 1)
    assert hit is None
    np.testing.assert_allclose(x, [0.3 - G * 0.005, 3.0 - G * 0.1], atol=1e-10)
