"""The closed loop with hard constraints: Bellman's principle with a state bound active,
the plant's violation closed loop against the open-loop replay, and summary.json's
``constraint_violation`` against an evaluation of the bound on ``closed_loop.csv``."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from mpdopt_cli import api
from mpdopt_cli.cli import app
from mpdopt_cli.mpc import controller as controller_module
from mpdopt_cli.mpc import run_mpc
from mpdopt_cli.spec import load_problem
from tests.mpc.mpc_problems import read_csv, write

V_MAX = 0.6


def bounded_text(plant: str = "", *, v_max: float = V_MAX, mpc: str = "") -> str:
    """Rest to rest over x = 0 -> 1 in 2 s with ½∫u², x'' = u/mass, v <= 0.6 and the end
    exact (hard).  Unbounded, the optimum's v peaks at 0.75: the bound is active from
    0.4 s to 1.4 s.  Ts is one step, so closed_loop.csv has a row at every plant node."""
    return "\n".join([
        'name = "di-bound"', 'states = ["x", "v"]', 'controls = ["u"]',
        "[parameters]", "mass = 1.0", "[initial]", "x = 0.0", "v = 0.0",
        "[state_bounds]", f"v = [-inf, {v_max}]",
        "[[phases]]", 'name = "p1"', "duration = 2.0", "steps = 10",
        "[phases.dynamics]", 'x = "v"', 'v = "u/mass"',
        "[phases.cost]", "Qx = [0.0, 0.0]", "Qu = 1.0",
        "[phases.point_constraint]", 'f = ["x - 1", "v"]', "Q = 100", "hard = true",
        "[solver]", 'method = "ddp"', 'backend = "numpy"', "max_iter = 500",
        "gtol = 1e-10", "constraint_tol = 1e-9", "continuation = []",
        "[mpc]", "sample_time = 0.2", "max_iter = 200", mpc,
        "[mpc.plant]", 'integrator = "rk4"', plant,
    ]) + "\n"


def test_bellman_with_an_active_state_bound(tmp_path):
    # No mismatch, no noise: each sample's constrained problem is the tail of the
    # one at t = 0 (the bound holds on the tail's nodes), so the loop retraces it.
    problem = load_problem(write(tmp_path, bounded_text()))
    prep = api.prepare(problem)
    reference = api.solve(prep)  # what `mpdopt solve` computes
    assert reference.success, reference.message
    assert np.sum(np.abs(reference.x[:, 1] - V_MAX) <= 1e-8) >= 4  # the bound is active
    loop = run_mpc(problem, prep=prep, replay=False)
    assert loop.status == 0, loop.message
    assert loop.converged.all()
    idx = [int(np.flatnonzero(np.isclose(reference.t, t, rtol=0, atol=1e-12))[0])
           for t in loop.t]
    err = np.abs(loop.x - reference.x[idx]).max()
    assert err <= 1e-6, err
    assert loop.constraint_violation <= 1e-8


@pytest.fixture(scope="module")
def mismatch(tmp_path_factory):
    """The loop on a plant 20 % lighter than modelled, through the command."""
    folder = tmp_path_factory.mktemp("mpc-bound")
    path = write(folder, bounded_text("parameters = { mass = 0.8 }"))
    done = CliRunner().invoke(app, ["mpc", str(path), "--out", str(folder / "out")])
    assert done.exit_code == 0, done.output
    assert "constraint violation" in done.output  # the end table's row
    summary = json.loads((folder / "out" / "summary.json").read_text())
    return folder / "out", summary


def test_closed_loop_violates_the_bound_less_than_the_replay(mismatch):
    # The first plan drives v to the bound in two steps; on the lighter plant the
    # replay overshoots it by 0.15 (v = 0.6 / 0.8).  The loop re-plans from the
    # measured v = 0.5 after one step and overshoots only in that step: 0.025.
    folder, summary = mismatch
    closed, opened = summary["constraint_violation"], summary["open_loop_constraint_violation"]
    assert opened == pytest.approx(0.15, abs=1e-6)
    assert closed == pytest.approx(0.025, abs=1e-6)
    assert closed < opened / 5
    (entry,) = summary["constraints"]
    assert (entry["name"], entry["kind"]) == ("state_bounds.v", "state_bound")
    assert entry["open_loop"] == opened
    assert (folder / "closed_loop_states.png").stat().st_size > 0


def test_constraint_violation_is_the_bound_on_the_csv_rows(mismatch):
    folder, summary = mismatch
    header, rows = read_csv(folder / "closed_loop.csv")
    v = np.array([float(r[header.index("v")]) for r in rows])
    assert len(rows) == 11  # every plant node (Ts is one step) and the end
    assert summary["constraint_violation"] == pytest.approx(
        float(np.max(np.maximum(v - V_MAX, 0.0))), rel=0, abs=1e-15)
    # the last sample's single step cannot meet x = 1 and v = 0 together: not
    # converged, its plan applied, the loop goes on
    converged = [r[header.index("converged")] for r in rows[:-1]]
    assert converged[-1] == "false" and summary["failures"] == 0
    assert summary["status"] == 0


def test_receding_multipliers_warm_start_the_next_sample(tmp_path, monkeypatch):
    # Receding: every sample's grid is the file's, so the previous sample's
    # multipliers and penalties (shifted like the controls) start the next
    # solve.  The same constrained optimum is reached (the states agree with a
    # loop whose samples start the multipliers afresh) in fewer iterations.
    text = bounded_text(v_max=0.56, mpc='mode = "receding"\nduration = 1.0')
    problem = load_problem(write(tmp_path, text))
    prep = api.prepare(problem)
    loops = {}
    for warm in (False, True):
        monkeypatch.setattr(controller_module, "WARM_MULTIPLIERS", warm)
        loops[warm] = run_mpc(problem, prep=prep, replay=False)
        assert loops[warm].status == 0 and loops[warm].converged.all(), loops[warm].message
    assert np.sum(np.abs(loops[True].x[:, 1] - 0.56) <= 1e-8) >= 2  # the bound is active
    assert np.abs(loops[True].x - loops[False].x).max() <= 1e-8
    assert loops[True].iterations[1:].sum() < loops[False].iterations[1:].sum()
