"""Hard control bounds and optimised durations against known optima.

* The minimum-time double integrator (problems/min-time-double-integrator.toml):
  T* = 2 sqrt(x0), bang-bang, switch at T*/2 on the phase boundary.
* A smoothed control under a bound its unbounded optimum violates: every
  node of u stays in the box.
* Sager's relaxed Lotka-Volterra fishing problem: J* = 1.34408.
* The real command's summary.json reports the optimised durations.
"""

import csv
import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import root

from mpdopt_cli import solve, write_results
from mpdopt_cli.api import Prepared, evaluate_controls
from mpdopt_cli.spec import load_problem, problem_from_dict

ROOT = Path(__file__).resolve().parents[2]
MIN_TIME = ROOT / "problems" / "min-time-double-integrator.toml"
FISHING = ROOT / "problems" / "lotka-volterra-fishing.toml"
MPDOPT = Path(sys.executable).with_name("mpdopt")


# --- minimum time ------------------------------------------------------------------------

def _min_time_data():
    with open(MIN_TIME, "rb") as fh:
        data = tomllib.load(fh)
    x0 = float(data["parameters"]["x0"])
    Q = float(data["phases"][1]["point_constraint"]["Q"])
    return x0, Q


def _reduced_optimum(x0, Q):
    """(T1, T2) minimising T1 + T2 + ½Q|(x, v)(T1 + T2)|² with u = -1 then +1.

    With u constant on each step x is a quadratic in t, which RK4 integrates
    exactly, so on bang-bang controls the discrete J of the solver IS this
    function of the two durations; the arc-selecting running cost is zero
    on it.  The stationarity conditions are solved to round-off.
    """
    def end_state(T1, T2):
        return x0 - T1**2 / 2 - T1 * T2 + T2**2 / 2, T2 - T1

    def grad(T):
        T1, T2 = T
        x, v = end_state(T1, T2)
        return [1 + Q * (x * (-T1 - T2) - v), 1 + Q * (x * (T2 - T1) + v)]

    sol = root(grad, [np.sqrt(x0)] * 2, tol=1e-13)
    # A residual of 1e-10 moves T by < 1e-14: the reduced Hessian's eigenvalues
    # are ≈ 8.9e3 and 1.0e5 at the optimum (Q times O(1)).
    assert np.max(np.abs(grad(sol.x))) < 1e-10, sol.message
    return sol.x


@pytest.fixture(scope="module")
def min_time():
    return solve(load_problem(MIN_TIME))


def test_min_time_durations(min_time):
    x0, Q = _min_time_data()
    res = min_time
    assert res.success, res.message
    T_star = 2 * np.sqrt(x0)
    # The end-point multiplier is the costate at T of the minimum-time problem,
    # ν = (2/T*, -1); the penalty trades a miss e = -ν/Q for time and shortens
    # the horizon by |ν|²/Q (+ O(1/Q²) ≈ 1e-8 here).
    nu2 = (2 / T_star) ** 2 + 1
    total = sum(res.durations)
    assert abs(total - (T_star - nu2 / Q)) < 1e-7, f"T = {total!r}"
    # Each arc lasts sqrt(x0) up to that shift (1.44e-4 s for Q = 1e4) ...
    for T_i in res.durations:
        assert abs(T_i - np.sqrt(x0)) <= nu2 / Q
    # ... and exactly as the reduced penalised problem says: it is the same discrete
    # J, all controls sit on their bounds, and gtol = 1e-9 on a reduced Hessian of
    # eigenvalues ≳ 8.9e3 leaves ~1e-13 (measured 1e-10; 1e-7 leaves margin for the
    # stopping iterate and still fails on a wrong dJ/dT).
    np.testing.assert_allclose(res.durations, _reduced_optimum(x0, Q), rtol=0, atol=1e-7)
    # The miss at the end is the predicted e = -ν/Q: |e| = 1.2e-4 m, to O(1/Q²).
    assert np.linalg.norm(res.x[-1]) == pytest.approx(np.sqrt(nu2) / Q, rel=1e-3)


def test_min_time_control_is_bang_bang_within_bounds(min_time):
    res = min_time
    u = res.u[:, 0]
    assert np.all(u >= -1.0) and np.all(u <= 1.0), "a control node leaves [-1, 1]"
    # The arc-selecting running cost makes the gradient of every step point out
    # of the box (by eps·h), so every step sits on its bound, with no exception.
    for i, sign in ((0, -1.0), (1, 1.0)):
        rows = res.phase_index == i
        np.testing.assert_array_equal(u[rows], sign)
    assert res.active_bound_fraction == {"u": 1.0}


def test_min_time_command_writes_the_optimised_durations(tmp_path):
    examples = sys.modules.get("test_examples")  # tests/e2e/test_examples.py, if collected
    background = getattr(examples, "BACKGROUND", None)
    if background is not None and background.covers(MIN_TIME):
        # the same command is the example's end-to-end run of this session,
        # made beside the tests (see tests/conftest.py): its folder is read
        proc, out = background.result(MIN_TIME), background.folder(MIN_TIME)
    else:
        out = tmp_path / "res"
        proc = subprocess.run([str(MPDOPT), "solve", str(MIN_TIME), "--out", str(out),
                               "--quiet"], cwd=tmp_path, capture_output=True, text=True,
                              timeout=300, env={**os.environ, "COLUMNS": "100"})
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["converged"] is True
    durations = summary["durations"]
    phases = summary["phases"]
    assert [p["name"] for p in phases] == ["accelerate", "brake"]
    assert phases[0]["t_start"] == 0.0
    assert phases[1]["t_start"] == phases[0]["t_end"]
    for p, d in zip(phases, durations):
        assert p["t_end"] - p["t_start"] == pytest.approx(d, abs=1e-12)
    x0, Q = _min_time_data()
    np.testing.assert_allclose(durations, _reduced_optimum(x0, Q), rtol=0, atol=1e-7)
    assert summary["active_bound_fraction"] == {"u": 1.0}

    with open(out / "trajectory.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    u = np.array([float(r["u"]) for r in rows])
    t = np.array([float(r["t"]) for r in rows])
    assert np.all(np.abs(u) <= 1.0)
    assert t[-1] == pytest.approx(phases[1]["t_end"], abs=1e-12)


# --- bounded smoothed control ------------------------------------------------------------

BOUND = 0.5


def _smoothed(bounded):
    # Rest-to-rest over 1 m in 3 s with ½∫u² dt: unbounded, u peaks at ≈ 0.67 > 0.5,
    # while |u| <= 0.5 still reaches (minimum time 2 sqrt(1/0.5) ≈ 2.83 s < 3 s).
    data = {
        "name": "smoothed-bounded",
        "states": ["x", "v"],
        "controls": ["u"],
        "initial": {"x": 1.0, "v": 0.0},
        "smoothing": {"enabled": True, "initial": {"u": 0.0}, "Qv": 1e-2},
        "phases": [{"duration": 3.0, "steps": 60, "dynamics": {"x": "v", "v": "u"},
                    "cost": {"Qu": 1.0},
                    "point_constraint": {"f": ["x", "v"], "Q": 1e4}}],
        "solver": {"method": "lbfgs", "tol": 0, "gtol": 1e-8, "max_iter": 2000},
    }
    if bounded:
        data["bounds"] = {"u": [-BOUND, BOUND]}
    return problem_from_dict(data)


def test_smoothed_control_nodes_stay_within_the_bound(tmp_path):
    free = solve(_smoothed(False))
    assert free.success, free.message
    assert np.abs(free.u).max() > BOUND + 0.1, "needs an unbounded optimum beyond the bound"

    problem = _smoothed(True)
    res = solve(problem)
    assert res.success, res.message
    u = res.u[:, 0]
    # Exact by construction (the node values are the box-bounded decision variables).
    assert np.all(np.abs(u) <= BOUND + 1e-6), f"max |u| = {np.abs(u).max()!r}"
    assert np.abs(u).max() >= BOUND - 1e-9, "the bound is never reached"
    assert res.active_bound_fraction["u"] > 0.1

    write_results(res, tmp_path / "res")
    with open(tmp_path / "res" / "trajectory.csv", newline="") as fh:
        csv_u = np.array([float(r["u"]) for r in csv.DictReader(fh)])
    assert np.all(np.abs(csv_u) <= BOUND + 1e-6)

    # Optimality, bracketed: the bound can only cost (J >= unbounded J), and the
    # solver's J must beat a feasible competitor, the unbounded nodes clipped.
    assert res.cost >= free.cost - 1e-12
    prep = Prepared(problem, "numpy")
    nodes = np.clip(free.u[:, 0], -BOUND, BOUND)
    h = 3.0 / 60
    rates = (np.diff(nodes) / h)[:, None]           # v_k = (u_{k+1} - u_k)/h, exact for du/dt = v
    clipped = evaluate_controls(prep, [rates]).cost
    assert res.cost < clipped


# --- Lotka-Volterra fishing --------------------------------------------------------------

SAGER_RELAXED = 1.34408   # Sager et al. 2006, relaxed optimum, 6 digits


def test_lotka_volterra_relaxed_optimum():
    res = solve(load_problem(FISHING))
    assert res.success, res.message
    # Lower side: the published value's rounding (5e-6); RK4's quadrature error at
    # h = 0.025 is ~1e-9.  A piecewise-constant w is a special relaxed control, so J
    # cannot fall below J* by more.  Upper side: that w cannot switch at the off-grid
    # switch times (t ≈ 2.43 and 3.9 s); the gap measured 1.8e-5 at 480 steps and
    # 1.8e-6 at 960, so 5e-5 leaves margin and still catches a wrong arc (a wrong
    # structure costs 1e-3 and more).
    assert SAGER_RELAXED - 5e-6 <= res.cost <= SAGER_RELAXED + 5e-5, f"J = {res.cost!r}"
    w, t = res.u[:, 0], res.t
    assert np.all((w >= 0.0) & (w <= 1.0))
    # The relaxed structure: no fishing, full fishing, then a singular arc inside (0, 1).
    np.testing.assert_array_equal(w[t <= 2.3], 0.0)
    np.testing.assert_array_equal(w[(t >= 2.6) & (t <= 3.8)], 1.0)
    singular = w[(t >= 4.1) & (t <= 7.0)]
    assert np.all((singular > 1e-3) & (singular < 1 - 1e-3))
    assert 0.25 < res.active_bound_fraction["w"] < 0.4
