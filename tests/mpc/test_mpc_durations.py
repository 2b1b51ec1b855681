"""The closed loop with optimised durations: the plant switches when the latest plan says.

The model: x' = a u in phase "slow" (its duration optimised), x' = b u in
phase "fast" (0.2 s), L = ½ u², a soft end x = 1 (Q = 10) and a cost w per
second.  The costate λ is constant (f and L do not depend on x), so the
optimal u is constant on each phase (u = -a λ, then -b λ), and a free
switch has H + w = ½u² + λ a u + w = 0, i.e. λ = -sqrt(2w)/a (w = 1/8,
a = 1: λ = -1/2).  The end condition λ = Q (x(T) - 1), from x_s at the
start of a remaining "slow" of R seconds, reads
λ (1 + Q (R + b² T2)) = Q (x_s - 1), so R = 2 (1 - x_s) - 1/Q - b² T2
= 2 (1 - x_s) - 0.9 (x_s = 0: R = 1.1 s, J = 0.4125).

RK4 integrates x' = const and q' = const exactly on any step, so every
grid's discrete optimum is this continuous one: the closed loop's grid
(the remaining steps of the current phase spread over its remaining
duration, the steps split at the sample times) differs from `mpdopt
solve`'s once the duration moves, and still every sample's problem has the
tail of the first optimum as its optimum (Bellman's principle on a problem
whose optimum every grid holds).  So the loop must reproduce the solve's
switch time, J and states to the optimiser's tolerance (gtol 1e-12: 1e-9 is
asserted).  On a problem whose optimum is not piecewise constant the
samples' optima differ from the first one's tail by the grids' difference.
"""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from mpdopt_cli import api
from mpdopt_cli.cli import app
from mpdopt_cli.mpc import run_mpc
from mpdopt_cli.spec import load_problem
from tests.mpc.mpc_problems import read_csv, write

Q, B, T2 = 10.0, 2.0, 0.2


def gain_text(mpc: str = "", *, plant: str = "", method: str = "lbfgs",
              fast: str = "", horizon: str = "", slow: float = 1.0) -> str:
    return f'''name = "two-gain"
states = ["x"]
controls = ["u"]
time_weight = 0.125
{horizon}
[parameters]
a = 1.0
b = {B}
[initial]
x = 0.0
[[phases]]
name = "slow"
duration = {slow}
optimize_duration = true
duration_bounds = [0.2, 2.0]
steps = 10
[phases.dynamics]
x = "a*u"
[phases.cost]
Qu = 1.0
[[phases]]
name = "fast"
duration = {T2}
steps = 4
{fast}
[phases.dynamics]
x = "b*u"
[phases.cost]
Qu = 1.0
[phases.point_constraint]
f = ["x - 1"]
Q = {Q}
[solver]
method = "{method}"
backend = "numpy"
max_iter = 400
gtol = 1e-12
[mpc]
sample_time = 0.08
{mpc}
[mpc.plant]
integrator = "rk4"
{plant}
'''


def _problem(tmp_path, text):
    return load_problem(write(tmp_path, text))


def _left(x_s: float) -> float:
    """The remaining "slow" duration the model's optimum plans from x_s (module docstring)."""
    return 2.0 * (1.0 - x_s) - 0.9


def test_bellman_commanded_switch_reproduces_the_solve(tmp_path):
    problem = _problem(tmp_path, gain_text())
    prep = api.prepare(problem)
    reference = api.solve(prep)
    switch = reference.phases[0].t_end
    assert switch == pytest.approx(1.1, abs=1e-9)  # the closed form
    assert reference.cost == pytest.approx(0.4125, abs=1e-12)
    loop = run_mpc(problem, prep=prep)
    assert loop.status == 0, loop.message
    assert loop.switch_kinds == ["switch"]
    assert loop.switch_times[0] == pytest.approx(switch, abs=1e-9)
    assert loop.closed_loop_cost == pytest.approx(reference.cost, abs=1e-9)
    # the plant's states at the samples: x = t/2, then 0.55 + 2 (t - 1.1)
    t = loop.t
    expect = np.where(t <= 1.1, 0.5 * t, 0.55 + 2.0 * (t - 1.1))
    np.testing.assert_allclose(loop.x[:, 0], expect, rtol=0, atol=1e-9)
    assert loop.t[-1] == pytest.approx(1.3, abs=1e-9)  # the end moved with the switch
    assert loop.phase == ["slow" if v < 1.1 else "fast" for v in t]


def test_a_mismatched_plant_switches_at_the_latest_plans_time(tmp_path):
    # The plant's "slow" gain is 0.9: at a sample in "slow" the plant is at
    # x_s = 0.45 t_s (u = 1/2 every plan), the plan's switch at
    # t_s + 2 (1 - x_s) - 0.9 = 1.1 + 0.1 t_s.  The plant follows the plan of
    # the last sample before that time: t_s = 1.2 (its switch 1.22 lies in
    # [1.2, 1.28); 1.12's, 1.212, does not lie in [1.12, 1.2)).
    problem = _problem(tmp_path, gain_text(plant="parameters = { a = 0.9 }"))
    loop = run_mpc(problem)
    assert loop.status == 0, loop.message
    assert loop.switch_times == [pytest.approx(1.22, abs=1e-9)]
    slow = [k for k, p in enumerate(loop.phase) if p == "slow"]
    np.testing.assert_allclose(loop.x[slow, 0], 0.45 * loop.t[slow], rtol=0, atol=1e-9)
    # "fast" from x = 0.549 at 1.22 under the 1.2 plan (u = 1) until 1.28; then
    # each re-plan from x_s with R2 left holds u = 2 Q (1 - x_s) / (1 + Q b² R2)
    x, t = 0.45 * 1.22 + 2.0 * (1.28 - 1.22), 1.28
    for t_next in (1.36, 1.42):
        u = B * Q * (1.0 - x) / (1.0 + Q * B * B * (1.42 - t))
        x, t = x + B * u * (t_next - t), t_next
    assert loop.t[-1] == pytest.approx(1.42, abs=1e-9)  # 0.2 s after the plant's switch
    assert loop.x[-1, 0] == pytest.approx(x, abs=1e-9)
    (res,) = loop.final_residuals
    assert res["closed_loop"] == pytest.approx(1.0 - x, abs=1e-9)
    # the replay follows the first plan: its switch at 1.1, then u = 1 to 1.3
    assert loop.open_loop_switch_times == [pytest.approx(1.1, abs=1e-9)]
    assert res["open_loop"] == pytest.approx(1.0 - (0.45 * 1.1 + 0.4), abs=1e-9)


def test_horizon_holds_what_remains(tmp_path):
    # Both durations optimised under horizon = 1.3: the Hamiltonians of the
    # two phases (-λ²/2 and -b²λ²/2) never meet, so "fast" takes its upper
    # bound 1.0 and "slow" 0.3; the loop ends at the horizon.
    text = gain_text(fast="optimize_duration = true\nduration_bounds = [0.1, 1.0]",
                     horizon="horizon = 1.3", slow=1.1)
    problem = _problem(tmp_path, text)
    prep = api.prepare(problem)
    reference = api.solve(prep)
    lam = -Q / (1.0 + Q * (0.3 + B * B * 1.0))
    J = 0.5 * lam**2 * (0.3 + B * B) + 0.5 * Q * (lam / Q) ** 2 + 0.125 * 1.3
    assert reference.cost == pytest.approx(J, abs=1e-9)
    loop = run_mpc(problem, prep=prep, replay=False)
    assert loop.status == 0, loop.message
    assert loop.switch_kinds == ["switch"]
    assert loop.switch_times == [pytest.approx(0.3, abs=1e-9)]
    # "fast", the current phase from 0.3 on, ends where its plans say: at the horizon
    assert loop.t[-1] == pytest.approx(1.3, abs=1e-9)
    assert loop.closed_loop_cost == pytest.approx(J, abs=1e-9)


def test_receding_with_an_optimised_duration(tmp_path):
    # Until the plant's switch the receding problem is the shrinking one
    # ("fast" not begun has its file duration in both), so the switch is at
    # 1.1; then "fast" is the last phase and recedes: every sample plans its
    # whole 0.2 s from t_s, u = b Q (1 - x_s) / (1 + Q b² 0.2).
    text = gain_text('mode = "receding"\nduration = 1.6')
    loop = run_mpc(_problem(tmp_path, text))
    assert loop.status == 0, loop.message
    assert loop.switch_times == [pytest.approx(1.1, abs=1e-9)]
    assert loop.t[-1] == pytest.approx(1.6, abs=1e-12) and loop.phase[-1] == "fast"
    x, t = 0.55 + 2.0 * 0.02, 1.12  # u = 1 of the first plan from 1.1 to 1.12
    k0 = int(np.flatnonzero(np.isclose(loop.t, 1.12))[0])
    for k in range(k0, len(loop.t) - 1):
        u = B * Q * (1.0 - x) / (1.0 + Q * B * B * T2)
        assert loop.u[k, 0] == pytest.approx(u, abs=1e-8), loop.t[k]
        assert loop.x[k, 0] == pytest.approx(x, abs=1e-9)
        x, t = x + B * u * 0.08, t + 0.08


def test_feedback_gains_between_samples(tmp_path):
    # ddp's gains: x' = a u, ½u² and the soft end make the discrete problem
    # LQ in x at fixed durations, with the Riccati value 1/P_k = 1/Q + b² T2
    # + R_k (R_k: what remains of "slow" from step k), so K_k = -1/(0.9 + R_k).
    # Ts = 0.22 holds two steps of the plan at first; the second step's input
    # must be U + K_1 (x - X_1), the plan's U = 1/2 and X_1 = x_s + h/2.
    text = gain_text("feedback = true", plant="parameters = { a = 0.9 }",
                     method="ddp").replace("sample_time = 0.08", "sample_time = 0.22")
    loop = run_mpc(_problem(tmp_path, text), replay=False)
    assert loop.status == 0, loop.message
    tr = loop.closed_loop
    checked = 0
    for s, t_s in enumerate(loop.t[:-1]):
        i = int(np.flatnonzero(np.isclose(tr.t, t_s, rtol=0, atol=1e-12))[0])
        if loop.phase[s] != "slow" or tr.t[i + 1] >= t_s + 0.22 - 1e-9:
            continue
        x_s, h = tr.x[i, 0], tr.t[i + 1] - tr.t[i]
        R = _left(x_s)
        if R <= h + 1e-9:  # the plan's switch inside the sample: no second "slow" step
            continue
        assert tr.u[i, 0] == pytest.approx(0.5, abs=1e-7)
        expect = 0.5 - (tr.x[i + 1, 0] - (x_s + 0.5 * h)) / (0.9 + R - h)
        assert tr.u[i + 1, 0] == pytest.approx(expect, abs=1e-7), t_s
        assert abs(tr.u[i + 1, 0] - 0.5) > 1e-4  # the gain did act
        checked += 1
    assert checked >= 4
    # across the plant's switch within a sample the plan's controls apply as
    # they are: "fast" holds the plan's u = -b λ = 1 though the plant's x
    # there is not the plan's (its gain, -b / (1/Q + b² R), would move it)
    (t_switch,) = loop.switch_times
    s = int(np.flatnonzero(loop.t <= t_switch)[-1])
    inside = (tr.t >= t_switch) & (tr.t < loop.t[s + 1] - 1e-12)
    assert inside.sum() >= 2
    np.testing.assert_allclose(tr.u[inside, 0], 1.0, rtol=0, atol=1e-7)


@pytest.mark.parametrize("mpc, key, words, kw", [
    ('mode = "receding"\nduration = 1.6', "horizon", "receding mode",
     {"horizon": "horizon = 1.3", "slow": 1.1,
      "fast": "optimize_duration = true\nduration_bounds = [0.1, 1.0]"}),
    ("duration = 0.8", "mpc.duration", "last phase ends", {}),
    ('mode = "receding"\nduration = 1.1', "mpc.duration", "whole number of samples", {}),
], ids=["receding-horizon", "shrinking-duration", "receding-duration"])
def test_what_is_still_refused_exits_2(tmp_path, mpc, key, words, kw):
    path = write(tmp_path, gain_text(mpc, **kw))
    result = CliRunner().invoke(app, ["mpc", str(path), "--out", str(tmp_path / "r")],
                                env={"COLUMNS": "200", "NO_COLOR": "1"})
    text = " ".join(result.output.split())
    assert result.exit_code == 2, result.output
    assert f"`{key}`" in text and words in text and "p.toml" in text
    assert not (tmp_path / "r").exists()


def test_the_results_folder_marks_the_commanded_switch(tmp_path):
    path = write(tmp_path, gain_text(plant="parameters = { a = 0.9 }"))
    done = CliRunner().invoke(app, ["mpc", str(path), "--out", str(tmp_path / "r"), "-q"])
    assert done.exit_code == 0, done.output
    import json
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["switch_kinds"] == ["switch"]
    assert summary["switch_times"] == [pytest.approx(1.22, abs=1e-9)]
    header, rows = read_csv(tmp_path / "r" / "closed_loop.csv")
    assert [r[1] for r in rows][-3:] == ["fast"] * 3
    for name in ("closed_loop_states.png", "closed_loop_controls.png"):
        assert (tmp_path / "r" / name).stat().st_size > 0


def test_a_phase_ended_late_leaves_bounds_that_fit_the_horizon(tmp_path):
    # The plant still in "slow" at 1.25 s of the 1.3 s horizon (a guard
    # crossed late behind a mismatch): the file's lower bounds ahead (1e-3
    # left of "slow", 0.1 of "fast") sum past the 0.05 s left, which the
    # restarted layout refused as bad input in the middle of the loop. They
    # shrink to fit; the solve on what is left runs.
    from mpdopt_cli.mpc import switched

    text = gain_text(fast="optimize_duration = true\nduration_bounds = [0.1, 1.0]",
                     horizon="horizon = 1.3", slow=1.1)
    problem = _problem(tmp_path, text)
    prep = api.prepare(problem)
    st = switched._State()
    steps, durations, bounds, horizon = switched._horizon(problem, st, 1.25, None, False)
    assert horizon == pytest.approx(0.05)
    lo, hi = sum(b[0] for b in bounds), sum(b[1] for b in bounds)
    assert lo <= horizon <= hi
    assert all(b[0] <= d <= b[1] for b, d in zip(bounds, durations))
    assert bounds[1][1] == 1.0 and bounds[1][0] < 0.1  # only what had to move
    layout = prep.layout.restart(x0=np.array([0.5]), t0=1.25, steps=steps,
                                 durations=durations, duration_bounds=bounds, horizon=horizon)
    assert sum(layout.durations_of(layout.initial())) == pytest.approx(0.05, abs=1e-12)
    # while the file's bounds fit, nothing moves
    steps, durations, bounds, horizon = switched._horizon(problem, st, 0.5, None, False)
    assert bounds[1] == (0.1, 1.0) and bounds[0] == (pytest.approx(1e-3), pytest.approx(1.5))
