"""Closed loops on the examples of problems/: cartpole-mpc.toml and
rover-upright-smooth-mpc.toml, as their headers say.

The loops run through the Python API (``run_mpc``) on the files' own
backend (numba: the model is compiled once, and tests/e2e/test_examples.py
compiles the same kernels for ``mpdopt solve``), shortened with overrides
where the whole loop is not the point.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mpdopt_cli.mpc import run_mpc
from mpdopt_cli.spec import load_problem

PROBLEMS = Path(__file__).resolve().parents[2] / "problems"
CARTPOLE = PROBLEMS / "cartpole-mpc.toml"


def test_cartpole_example_is_receding_and_balances_past_its_horizon():
    problem = load_problem(CARTPOLE)
    horizon = sum(ph.duration for ph in problem.phases)
    assert problem.mpc.mode == "receding"
    assert problem.mpc.duration > 2 * horizon  # the swing-up, then the balance
    # A shortened loop, still twice the horizon: a shrinking loop would end
    # with the first plan's horizon, a receding one re-plans 1 s ahead to the end.
    short = load_problem(CARTPOLE, ["mpc.duration=2.0"])
    loop = run_mpc(short, replay=False)
    assert loop.status == 0, loop.message
    assert loop.mode == "receding"
    assert loop.first_plan.t[-1] == pytest.approx(horizon)
    assert len(loop.solve_s) == 50 and loop.t[-1] == pytest.approx(2.0)
    assert not loop.failed.any()
    assert set(loop.phase) == {"swingup"}
    # On the plant (DOP853, the heavier pole, the noise): swung up by 1.6 s
    # and held there, at rest near the cart's target at the end.
    q1, q2, dq2 = loop.x[:, 0], loop.x[:, 1], loop.x[:, 3]
    late = loop.t >= 1.6
    assert np.abs(q2[late] - math.pi).max() < 0.3
    assert abs(q2[-1] - math.pi) < 0.1
    assert abs(dq2[-1]) < 0.5 and abs(q1[-1] - 1.0) < 0.1


ROVER = PROBLEMS / "rover-upright-smooth-mpc.toml"


def test_rover_example_closed_loop_makes_the_upright_the_replay_misses():
    """rover-upright-smooth-mpc.toml as it is (its header has the numbers).

    The smoothed rover in a shrinking loop against a 20 % heavier arm and a
    torque pulse on it after the lift-off.  Measured: |f| at the end 0.079
    closed loop against 9.18 replayed (a factor 116), J 65.9 against 5306.
    Without the controller's cold retry (a warm-started solve that ends above
    the previous sample's J is solved again from the cold start) the same
    loop ends at |f| 3.9: its samples right after the lift-off converge to a
    plan that spins the arm round.
    """
    problem = load_problem(ROVER)
    assert problem.mpc.mode == "shrinking"
    assert problem.mpc.plant.parameters == {"Mp": 0.48}  # 20 % above the model's 0.4
    assert problem.mpc.plant.disturbance
    loop = run_mpc(problem)
    assert loop.status == 0, loop.message
    assert len(loop.solve_s) == 100 and not loop.failed.any()
    assert loop.t[-1] == pytest.approx(4.0)
    by_phase = {r["phase"]: r for r in loop.final_residuals}
    lifted, switch = by_phase["lifted"], by_phase["roving"]
    # the replay (the first plan, open loop on the same plant) misses the upright
    assert lifted["open_loop"] > 5
    # the closed loop makes it: near upright at rest at the start position
    assert lifted["closed_loop"] < 0.1
    assert lifted["closed_loop"] < lifted["open_loop"] / 50
    assert switch["closed_loop"] < switch["open_loop"]
    theta, dtheta = loop.x[-1, 0], loop.x[-1, 1]
    assert abs(theta) < 0.1 and abs(dtheta) < 0.1
    assert loop.closed_loop_cost < loop.open_loop_cost / 10
