"""Guarded problems in every loop mode: receding, with smoothing, and ddp's feedback.

The model is the dropped ball of ``test_mpc_guards.py``, steered to
y = 0.5 m at 0.5 s after its bounce (e = 0.8), on the RK4 plant with no
mismatch and no noise.
"""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from mpdopt_cli.cli import app
from mpdopt_cli.mpc import run_mpc
from tests.mpc.test_mpc_guards import G, _problem, loop_text
from tests.mpc.mpc_problems import write

RECEDING = 'max_iter = 30\nmode = "receding"\nduration = 1.0\n'


@pytest.fixture(scope="module")
def shrinking():
    return run_mpc(_problem(loop_text("rk4")), replay=False)


@pytest.fixture(scope="module")
def receding():
    return run_mpc(_problem(loop_text("rk4").replace("max_iter = 30\n", RECEDING)))


def _after_bounce_u0(y: float, vy: float, T: float = 0.5, N: int = 10,
                     Q: float = 100.0, target: float = 0.5) -> float:
    """The first input of the after-bounce phase solved alone from (y, vy) over T, N steps.

    RK4 is exact for y'' = u - g with u held on a step, so the discrete
    problem is the QP min ½ h |u|² + ½ Q (c·u + r)², y_N = r + target + c·u
    with c_k = h²/2 + h (T - (k + 1) h): u = -β c, β = Q r / (h + Q |c|²).
    """
    h = T / N
    c = h * h / 2 + h * (T - (np.arange(N) + 1) * h)
    r = y + vy * T - G * c.sum() - target
    beta = Q * r / (h + Q * (c @ c))
    return float(-beta * c[0])


def test_receding_with_a_guard_switches_where_the_shrinking_loop_does(shrinking, receding):
    # Until the bounce both loops solve the same problems (the after-bounce
    # phase not begun has its file duration in both modes): the same plant,
    # the same crossing.
    assert receding.status == 0, receding.message
    assert receding.switch_kinds == ["guard"]
    assert receding.switch_times == pytest.approx(shrinking.switch_times, abs=1e-9)
    before = receding.t < receding.switch_times[0]
    np.testing.assert_allclose(receding.x[before], shrinking.x[:before.sum()], rtol=0,
                               atol=1e-9)
    # the receding loop runs its duration, in the plant's last phase
    assert receding.t[-1] == pytest.approx(1.0, abs=1e-12)
    assert receding.phase[-1] == "after-bounce"
    assert shrinking.t[-1] == pytest.approx(shrinking.switch_times[0] + 0.5, abs=1e-12)


def test_receding_after_the_bounce_solves_the_phase_as_written(receding):
    # after the bounce every sample solves the after-bounce phase alone, its
    # whole file duration (0.5 s, 10 steps) from t_s: the horizon recedes
    after = [k for k in range(len(receding.t) - 1) if receding.phase[k] == "after-bounce"]
    assert len(after) >= 4
    for k in after:
        y, vy = receding.x[k]
        assert receding.u[k, 0] == pytest.approx(_after_bounce_u0(y, vy), abs=1e-6), k


def test_smoothing_carries_the_control_state_through_the_reset():
    from mpdopt_cli import api
    from mpdopt_cli.mpc.plant import Plant

    text = loop_text("rk4").replace("[[phases]]", "[smoothing]\nenabled = true\nQv = 0.01\n"
                                    "[[phases]]", 1)
    problem = _problem(text)
    prep = api.prepare(problem)
    # the plant's state is the model's [y, vy, uy]: the reset maps vy only (section 7)
    plant = Plant(prep, problem)
    np.testing.assert_array_equal(plant.reset(np.array([0.0, -4.0, 0.3]), 0.45, 1),
                                  [0.0, 0.8 * 4.0, 0.3])
    loop = run_mpc(problem, prep=prep)
    assert loop.status == 0, loop.message
    (t_hit,) = loop.switch_times
    tr = loop.closed_loop
    i = int(np.flatnonzero(np.isclose(tr.t, t_hit, rtol=0, atol=1e-12))[0])
    # the trajectory shows the switch in two rows, x- then x+ = R(x-): the
    # plant's reset maps vy (e = 0.8) and carries the control state
    assert tr.t[i + 1] == t_hit and tr.x[i, 0] == pytest.approx(0.0, abs=1e-9)
    assert tr.x[i + 1, 1] == pytest.approx(-0.8 * tr.x[i, 1], rel=1e-15) and tr.x[i, 1] < -4
    assert tr.u[i + 1, 0] == tr.u[i, 0]
    # u at every sample (closed_loop.csv's control) is the plant's u-state there
    for k in range(len(loop.t)):
        j = int(np.flatnonzero(np.isclose(tr.t, loop.t[k], rtol=0, atol=1e-12))[0])
        assert loop.u[k, 0] == tr.u[j, 0]
    assert loop.v is not None and loop.v.shape == loop.u.shape
    # the replay of the first plan crosses where the first plan put its
    # guard's end: on the same RK4 grid the plant's states at the plan's nodes
    # are the plan's, and y at the plan's last flight node is 0 to
    # constraint_tol (1e-6), so the crossing differs by at most 1e-6 / |vy|
    # (|vy| about 4.4 m/s at the ground)
    planned = float(loop.first_plan.t[10])  # after the flight's 10 steps
    assert loop.open_loop_switch_times == [pytest.approx(planned, abs=1e-6 / 4.0)]


#: The ball planned by ddp (model g = 9.81) on a plant whose g is 9.0: the
#: ball falls slower than planned, so the plant leaves every plan.
DDP = loop_text("rk4", "parameters = { g = 9.0 }").replace('method = "lbfgs"', 'method = "ddp"')


def _ddp_loop(feedback: bool):
    """The mismatched ddp loop and every sample's Result (in sample order)."""
    from mpdopt_cli import api
    from mpdopt_cli.mpc import switched

    text = DDP.replace("max_iter = 30\n", "max_iter = 30\nfeedback = true\n" if feedback
                       else "max_iter = 30\n", 1)
    results, original = [], api.solve

    def solve(prep, **kw):
        result = original(prep, **kw)
        results.append(result)
        return result

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(switched.api, "solve", solve)
        loop = run_mpc(_problem(text), replay=False)
    return loop, results


@pytest.fixture(scope="module")
def fed():
    """(loop with feedback, its results, loop without, its results); one ddp model."""
    return (*_ddp_loop(True), *_ddp_loop(False))


def _row(tr, t: float) -> int:
    (rows,) = np.nonzero(np.isclose(tr.t, t, rtol=0, atol=1e-12))
    return int(rows[-1])  # a switch's two rows: x+ is the later one


def test_ddp_gains_through_the_guard_one_array_per_phase(fed):
    loop, results, _, _ = fed
    assert loop.status == 0, loop.message and loop.method == "ddp"
    assert len(results) == len(loop.t) - 1
    (t_hit,) = loop.switch_times
    for t_s, result in zip(loop.t, results):
        # the gains on the model's states (n = 2, m = 1) of each phase of the
        # re-planned problem: both phases before the bounce (the flight's steps
        # in proportion to what it has left), the after-bounce phase alone after
        steps = [len(u) - 1 for u in np.split(result.u, np.cumsum(
            [len(g) + 1 for g in result.gains])[:-1])]
        assert [g.shape for g in result.gains] == [(N, 1, 2) for N in steps]
        assert len(result.gains) == (2 if t_s < t_hit else 1)
        assert all(np.isfinite(g).all() for g in result.gains)
    assert [g.shape for g in results[0].gains] == [(10, 1, 2), (10, 1, 2)]


def test_feedback_applies_the_gains_after_the_bounce_and_the_plan_before(fed):
    loop, results, _, _ = fed
    tr = loop.closed_loop
    (t_hit,) = loop.switch_times
    checked = {"after": 0, "flight": 0}
    for t_s, result in zip(loop.t[:-1], results):
        if len(result.gains[0]) < 2:  # the last step: applied from its sample, no later one
            continue
        if t_s > t_hit:  # after the bounce: a fixed phase, u = U_k + K_k (x - X_k)
            k, t_k = 1, t_s + float(result.t[1] - result.t[0])
            U, X, K = result.u[k], result.x[k], result.gains[0][k]
            x = tr.x[_row(tr, t_k)]
            expected = U + K @ (x - X)
            assert np.abs(K @ (x - X)).max() > 1e-4  # the plant has left the plan
            assert tr.u[_row(tr, t_k)] == pytest.approx(expected, rel=0, abs=1e-12)
            checked["after"] += 1
        elif t_s + 0.1 < t_hit:  # in flight, the guard's phase: the plan alone
            h = float(result.t[1] - result.t[0])
            t_k = t_s + h
            x = tr.x[_row(tr, t_k)]
            assert np.abs(result.gains[0][1] @ (x - result.x[1])).max() > 1e-4
            assert tr.u[_row(tr, t_k)] == pytest.approx(result.u[1], rel=0, abs=1e-12)
            checked["flight"] += 1
    assert checked["after"] >= 3 and checked["flight"] >= 2
    # the sample the bounce falls in: after the plant's switch the plan's
    # after-bounce controls as they are (timed from the plant's switch)
    s = int(np.searchsorted(loop.t, t_hit)) - 1
    result = results[s]
    N0 = len(result.gains[0])
    after = result.u[N0 + 1:]
    i = _row(tr, t_hit)
    assert tr.u[i] == pytest.approx(after[0], rel=0, abs=1e-12)


def test_feedback_ends_no_worse_than_the_plan_alone_on_a_mismatched_plant(fed):
    loop, _, plain, _ = fed
    assert plain.status == 0, plain.message
    (fb,), (no_fb,) = loop.final_residuals, plain.final_residuals
    # measured: 0.0469 with the gains after the bounce, 0.0516 without; with
    # the gains in the flight too (the duration held at the plan's), 0.0582
    assert fb["closed_loop"] <= no_fb["closed_loop"]
    assert loop.closed_loop_cost <= plain.closed_loop_cost


@pytest.mark.parametrize("extra, key, words", [
    ("duration = 1.0\n", "mpc.duration", "last phase ends"),
    ('mode = "receding"\nduration = 1.05\n', "mpc.duration", "whole number of samples"),
], ids=["shrinking-duration", "receding-duration"])
def test_guarded_bad_input_exits_2(tmp_path, extra, key, words):
    path = write(tmp_path, loop_text().replace("max_iter = 30\n", "max_iter = 30\n" + extra))
    result = CliRunner().invoke(app, ["mpc", str(path), "--out", str(tmp_path / "r")],
                                env={"COLUMNS": "200", "NO_COLOR": "1"})
    text = " ".join(result.output.split())
    assert result.exit_code == 2, result.output
    assert f"`{key}`" in text and words in text


def test_the_closed_loop_figures_mark_the_guard(receding, tmp_path, monkeypatch):
    from mpdopt_cli.mpc import report

    drawn = []
    monkeypatch.setattr(report, "save_figure", lambda fig, path: drawn.append(fig) or path)
    report.draw_closed_loop_states(receding, tmp_path / "s.png")
    report.draw_closed_loop_controls(receding, tmp_path / "c.png")
    (t_hit,) = receding.switch_times
    for fig in drawn:
        for ax in fig.axes:
            # one vertical dotted line (the guard) besides the curves; the
            # first plan's curve is dotted too, but not vertical
            marks = [ln for ln in ax.get_lines() if ln.get_linestyle() == ":"
                     and len(set(ln.get_xdata())) == 1]
            assert [float(ln.get_xdata()[0]) for ln in marks] == [t_hit]
        labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
        assert labels.count("guard") == 1 and "switch" not in labels
