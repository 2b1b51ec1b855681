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


def loop_text(integrator: str = "dop853", plant: str = "") -> str:
    """The dropped ball steered to y = 0.5 m at 0.5 s after its bounce (soft end point)."""
    return f'''name = "ball-target"
states = ["y", "vy"]
controls = ["uy"]
[parameters]
g = {G}
e = {E}
yt = 0.5
[initial]
y = {H}
vy = 0
[[phases]]
name = "flight"
duration = 0.45
duration_bounds = [0.1, 1.0]
steps = 10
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
[phases.point_constraint]
f = ["y - yt"]
Q = 100.0
[solver]
method = "lbfgs"
backend = "numpy"
max_iter = 300
[mpc]
sample_time = 0.1
max_iter = 30
[mpc.plant]
integrator = "{integrator}"
{plant}
'''


def _problem(text: str):
    folder = Path(tempfile.mkdtemp(prefix="mpdopt-mpc-guard-"))
    path = folder / "ball.toml"
    path.write_text(text, encoding="utf-8")
    return load_problem(path)


def test_closed_loop_through_a_bounce_beats_the_replay_under_a_mismatched_e(tmp_path):
    import json

    from mpdopt_cli.mpc import run_mpc, write_mpc_results
    from tests.mpc.mpc_problems import read_csv

    # the plant bounces with e = 0.7, the model plans with 0.8: the replay of
    # the first plan lands about 0.2 m short; re-planning after the bounce
    # (from the plant's phase, at its measured rebound) corrects most of it
    result = run_mpc(_problem(loop_text("dop853", "parameters = { e = 0.7 }")))
    assert result.status == 0, result.message
    assert len(result.switch_times) == 1
    # the first plan's light braking delays the impact a little past free fall
    assert math.sqrt(2 * H / G) - 0.01 < result.switch_times[0] < 0.5
    (res,) = result.final_residuals
    assert res["closed_loop"] < 0.5 * res["open_loop"]
    assert result.closed_loop_cost < result.open_loop_cost
    # the loop ends with the plant's last phase: 0.5 s after the plant's bounce
    assert result.t[-1] == pytest.approx(result.switch_times[0] + 0.5, abs=1e-12)
    write_mpc_results(result, tmp_path / "out", figures=False)
    header, rows = read_csv(tmp_path / "out" / "closed_loop.csv")
    phase = [r[header.index("phase")] for r in rows]
    times = [float(r[header.index("t")]) for r in rows]
    # the plant's own phase at every sample (not the plan's schedule)
    assert phase == ["flight" if t < result.switch_times[0] else "after-bounce" for t in times]
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["switch_times"] == pytest.approx(result.switch_times, abs=1e-12)


def test_states_and_controls_figures_mark_the_guarded_switch(tmp_path, monkeypatch):
    from mpdopt_cli.report import figures

    result = api.solve(_problem(loop_text()))
    switch = result.phases[0].t_end
    drawn = []
    monkeypatch.setattr(figures, "save_figure", lambda fig, path: drawn.append(fig) or path)
    figures.draw_states([(None, result)], tmp_path / "states.png")
    figures.draw_controls([(None, result)], tmp_path / "controls.png")
    for fig in drawn:
        for ax in fig.axes:
            dotted = [ln for ln in ax.get_lines() if ln.get_linestyle() == ":"]
            # one dotted line at the guard's switch on every axis
            assert [ln.get_xdata()[0] for ln in dotted] == [switch]
        legend = fig.axes[0].get_legend()
        assert legend is not None and [t.get_text() for t in legend.get_texts()] == ["guard"]
