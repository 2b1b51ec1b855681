"""Closed loops on the examples of problems/: cartpole-mpc.toml as its header
says, and the rover of rover-upright-smooth.toml against a mismatched plant.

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


ROVER = PROBLEMS / "rover-upright-smooth.toml"

#: The paper's smoothed rover as a shrinking-horizon loop against a plant
#: whose arm is 20 % heavier than modelled and which is hit by a torque
#: pulse on the arm in the lifted phase (an acceleration of -20 rad/s² at
#: its peak, Δθ' ≈ -1.8 rad/s), re-planned every 2 steps with at most 50
#: ddp iterations and the gains between samples.  The lifted phase's end
#: penalty is 1e3 instead of the file's 1e6: with 1e6 a sample's solve,
#: warm-started from the shifted plan rolled out open loop from the measured
#: state, does not recover from the heavier arm's deviation after the
#: switch, and the closed loop ends further from upright than the replay
#: (measured: |f| 13.6 with 20 iterations a sample, 23.8 with 200, against
#: 8.3 replayed).
ROVER_LOOP = [
    'solver.method="ddp"', "phases[1].point_constraint.Q=1e3",
    "mpc.sample_time=0.04", "mpc.max_iter=50", "mpc.feedback=true",
    "mpc.plant.parameters.Mp=0.48",
    'mpc.plant.disturbance.dtheta="-20*exp(-((t - 2.4)/0.05)**2)"',
]


def test_rover_closed_loop_ends_nearer_upright_than_the_replay():
    loop = run_mpc(load_problem(ROVER, ROVER_LOOP))
    assert loop.status == 0, loop.message
    assert len(loop.solve_s) == 75 and not loop.failed.any()
    by_phase = {r["phase"]: r for r in loop.final_residuals}
    lifted, switch = by_phase["lifted"], by_phase["roving"]
    # measured: |f| 1.93 closed loop against 8.30 replayed (a factor 4.3) at
    # the end, 5.1e-4 against 2.7e-3 (a factor 5.3) at the switch
    assert lifted["closed_loop"] < lifted["open_loop"] / 3
    assert switch["closed_loop"] < switch["open_loop"] / 3
    # the replay is the first plan, open loop on the same plant: it misses
    assert lifted["open_loop"] > 5
