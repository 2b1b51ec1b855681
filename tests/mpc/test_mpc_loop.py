"""The closed loop through the Python API: Bellman's principle, the plant, noise, mismatch."""

from __future__ import annotations

import numpy as np
import pytest

from typer.testing import CliRunner

from mpdopt_cli import api
from mpdopt_cli.cli import app
from mpdopt_cli.errors import ProblemError
from mpdopt_cli.mpc import run_mpc, write_mpc_results
from mpdopt_cli.mpc import controller as controller_module
from mpdopt_cli.mpc.plant import Plant
from mpdopt_cli.spec import load_problem
from tests.mpc.mpc_problems import lq_text, read_csv, write

RK4_PLANT = '[mpc]\nsample_time = 0.4\n[mpc.plant]\nintegrator = "rk4"\n'


def _at_samples(t_solve, x_solve, t_loop):
    """Rows of a solve's trajectory at the loop's times (the first row of a repeated time)."""
    idx = [int(np.flatnonzero(np.isclose(t_solve, t, rtol=0, atol=1e-12))[0]) for t in t_loop]
    return x_solve[idx]


def test_bellman_shrinking_rk4_reproduces_the_open_loop_optimum(tmp_path):
    # With no mismatch and no noise, each sample's problem is the tail of the
    # one solved at t = 0, whose optimum is the tail of the first optimum.
    path = write(tmp_path, lq_text(RK4_PLANT))
    # `mpdopt solve`'s own calls (in this process: one command start saved)
    api.write_results(api.solve(load_problem(path)), tmp_path / "solve", figures=False)
    # the command itself, in this process (its start-up is not what is tested here)
    done = CliRunner().invoke(app, ["mpc", str(path), "--out", str(tmp_path / "mpc"), "-q"])
    assert done.exit_code == 0, done.output
    h_s, rows_s = read_csv(tmp_path / "solve" / "trajectory.csv")
    h_m, rows_m = read_csv(tmp_path / "mpc" / "closed_loop.csv")
    assert h_m[:4] == ["t", "phase", "x", "v"]
    assert len(rows_m) == 5 + 1  # one row per sample and one at the end
    t_s = np.array([float(r[0]) for r in rows_s])
    x_s = np.array([[float(r[2]), float(r[3])] for r in rows_s])
    t_m = np.array([float(r[0]) for r in rows_m])
    x_m = np.array([[float(r[2]), float(r[3])] for r in rows_m])
    err = np.abs(x_m - _at_samples(t_s, x_s, t_m)).max()
    assert err <= 1e-6, err


@pytest.mark.parametrize("kind", ["two-phase", "smoothed", "ddp"])
def test_bellman_on_two_phases_and_with_smoothing(kind):
    text = lq_text(RK4_PLANT.replace("0.4", "0.2"), phases=2 if kind == "two-phase" else 1,
                   smoothing=kind == "smoothed")
    if kind == "ddp":  # the restarted stagewise kernels (x0, t0, steps at run time)
        text = text.replace('method = "lbfgs"', 'method = "ddp"')
    problem = load_problem(_tmp_file(text))
    prep = api.prepare(problem)
    reference = api.solve(prep)
    loop = run_mpc(problem, prep=prep, replay=False)
    assert loop.status == 0, loop.message
    err = np.abs(loop.x - _at_samples(reference.t, reference.x, loop.t)).max()
    assert err <= 1e-6, err
    # the closed loop's J on the plant is the optimum's J (the same discrete problem)
    assert loop.closed_loop_cost == pytest.approx(reference.cost, rel=1e-9)


def _tmp_file(text, _seen=[]):  # noqa: B006 - a per-session counter
    import tempfile
    from pathlib import Path
    folder = Path(tempfile.mkdtemp(prefix="mpdopt-mpc-test-"))
    return write(folder, text)


def test_plant_dop853_matches_the_closed_form():
    # x'' = u/mass + d with the plant's mass 2 and d = 0.25: x(t) is a parabola,
    # and the running cost ½(x² + v²) + ½ 0.1 u² a polynomial in t.
    text = lq_text('[mpc]\nsample_time = 0.4\n[mpc.plant]\nparameters = { mass = 2.0 }\n'
                   'initial = { v = 0.5 }\ndisturbance = { v = "0.25" }\n')
    problem = load_problem(_tmp_file(text))
    plant = Plant(api.prepare(problem), problem)
    np.testing.assert_array_equal(plant.x0, [1.0, 0.5])
    u, t0, h = 0.6, 0.3, 0.7
    x, dq = plant.advance(plant.x0, np.array([u]), t0, h, 0)
    a = u / 2.0 + 0.25
    P = np.polynomial.Polynomial
    xt, vt = P([1.0, 0.5, a / 2]), P([0.5, a])
    q = (0.5 * (xt**2 + vt**2) + 0.5 * 0.1 * u**2).integ()
    np.testing.assert_allclose(x, [xt(h), vt(h)], rtol=0, atol=1e-10)
    assert dq == pytest.approx(q(h) - q(0), rel=1e-10)
    # the model's own grid (one RK4 step): exact for a parabola
    rk4 = Plant(api.prepare(problem), problem)
    rk4.integrator = "rk4"
    x4, _ = rk4.advance(plant.x0, np.array([u]), t0, h, 0)
    np.testing.assert_allclose(x4, [xt(h), vt(h)], rtol=0, atol=1e-13)


NOISY = ('[mpc]\nsample_time = 0.4\nmax_iter = 5\n[mpc.plant]\nparameters = { mass = 1.2 }\n'
         'disturbance = { v = "0.2*sin(3*t)" }\nprocess_noise = { v = 0.05 }\n'
         'measurement_noise = { x = 0.01, v = 0.01 }\nseed = 7\n')


def test_same_seed_same_closed_loop_csv(tmp_path):
    problem = load_problem(write(tmp_path, lq_text(NOISY)))
    prep = api.prepare(problem)
    tables = []
    for k, seed in enumerate((None, None, 8)):
        folder = write_mpc_results(run_mpc(problem, prep=prep, seed=seed, replay=False),
                                   tmp_path / f"r{k}", figures=False)
        header, rows = read_csv(folder / "closed_loop.csv")
        drop = header.index("solve_s")
        tables.append([r[:drop] + r[drop + 1:] for r in rows])
    assert tables[0] == tables[1]
    assert tables[0] != tables[2]  # another seed, other noise
    assert "x_measured" in header


MISMATCH = ('[mpc]\nsample_time = 0.2\nmax_iter = 10\n[mpc.plant]\nparameters = { mass = 1.5 }\n'
            'disturbance = { v = "-0.3" }\n')


def test_closed_loop_corrects_a_mismatched_plant():
    problem = load_problem(_tmp_file(lq_text(MISMATCH)))
    loop = run_mpc(problem)
    assert loop.status == 0, loop.message
    (res,) = loop.final_residuals
    # measured: closed loop 0.135, open-loop replay 0.656 (4.9 times smaller; the
    # last sample's drift cannot be corrected inside that sample)
    assert res["closed_loop"] < res["open_loop"] / 3, res
    assert loop.closed_loop_cost < loop.open_loop_cost


def test_a_failed_solve_falls_back_to_the_shifted_plan(monkeypatch):
    problem = load_problem(_tmp_file(lq_text(NOISY)))
    real = api.solve
    calls = []

    def failing(prep, **kw):
        result = real(prep, **kw)
        calls.append(1)
        if len(calls) == 3:  # the third sample's solve "blows up"
            result.status, result.cost = 2, float("inf")
        return result

    monkeypatch.setattr(controller_module.api, "solve", failing)
    loop = run_mpc(problem, replay=False)
    assert loop.failures == 1 and loop.failed[2] and loop.status == 1
    assert "1 of 5 solves failed" in loop.message
    assert len(loop.t) == 6  # the loop still ran to its end


TRACKING = '''name = "tracking"
states = ["x"]
controls = ["u"]
[initial]
x = 0.0
[[phases]]
duration = 1.0
steps = 10
[phases.dynamics]
x = "u"
[phases.cost]
Qu = 0.01
running = "10*(x - sin(2*t))**2"
[solver]
method = "lbfgs"
backend = "numpy"
max_iter = 200
continuation = []
[mpc]
sample_time = 0.1
duration = 3.0
mode = "receding"
max_iter = 30
[mpc.plant]
integrator = "rk4"
'''


def test_receding_tracks_a_reference_in_absolute_time():
    # `t` in the running cost is the absolute time: every sample's plan tracks
    # sin(2 t) from its own start, so the plant follows the reference through
    # the whole 3 s (a reference in time since the sample would be sin(2 (t - t_s))).
    loop = run_mpc(load_problem(_tmp_file(TRACKING)))
    assert loop.status == 0, loop.message
    assert loop.samples == 30 and loop.t[-1] == pytest.approx(3.0)
    late = loop.t >= 1.0
    miss = np.abs(loop.x[late, 0] - np.sin(2 * loop.t[late])).max()
    assert miss < 0.1, miss
    # the first plan covers 1 s only: replayed (its last control held) it drifts away
    replay = loop.open_loop
    assert np.abs(replay.x[-1, 0] - np.sin(2 * replay.t[-1])) > 5 * miss


def test_feedback_gains_correct_between_samples():
    # Two steps per sample: without feedback the second step's control is the
    # plan's, with it u = u_plan + K (x - x_plan) from ddp's last backward pass.
    out = {}
    for feedback in ("false", "true"):
        text = lq_text(f'[mpc]\nsample_time = 0.4\nmax_iter = 5\nfeedback = {feedback}\n'
                       + MISMATCH[MISMATCH.index("[mpc.plant]"):]).replace(
                           'method = "lbfgs"', 'method = "ddp"')
        loop = run_mpc(load_problem(_tmp_file(text)))
        assert loop.status == 0 and loop.method == "ddp", loop.message
        out[feedback] = loop
    # measured: |f| 0.135 with the gains, 0.332 without; J 1.78 and 6.46
    assert out["true"].final_residuals[0]["closed_loop"] < \
        0.6 * out["false"].final_residuals[0]["closed_loop"]
    assert out["true"].closed_loop_cost < 0.5 * out["false"].closed_loop_cost
    # the first control of every sample is the plan's own (x = x_plan there)
    np.testing.assert_allclose(out["true"].u[0], out["false"].u[0], rtol=1e-12)


def test_feedback_needs_the_ddp_method():
    text = lq_text('[mpc]\nsample_time = 0.4\nfeedback = true\n')
    with pytest.raises(ProblemError, match="mpc.feedback"):
        run_mpc(load_problem(_tmp_file(text)))


def test_nothing_is_compiled_inside_the_loop(monkeypatch):
    # Once the controller exists, a code generation, a model compile or a new
    # set of ddp kernels inside the loop fails the test.
    from mpdopt_cli.backends import numba_backend
    from mpdopt_cli.ddp import kernels as numba_stagewise
    from mpdopt_cli.mpc import loop as loop_module
    from mpdopt_cli.symbolic import compile as compile_module

    def forbidden(*args, **kwargs):
        raise AssertionError("compiled inside the loop")

    class Trapped(controller_module.Controller):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            for module, name in ((compile_module, "compile_source"),
                                 (compile_module, "compile_model"),
                                 (controller_module.api, "compile_model"),
                                 (numba_backend, "load_module"),
                                 (numba_stagewise, "load_module"),
                                 (numba_stagewise.Stagewise, "__init__")):
                monkeypatch.setattr(module, name, forbidden)

    monkeypatch.setattr(loop_module, "Controller", Trapped)
    text = lq_text(RK4_PLANT.replace("0.4", "0.2"), phases=2).replace(
        'method = "lbfgs"', 'method = "ddp"')
    loop = run_mpc(load_problem(_tmp_file(text)), replay=False)
    assert loop.status == 0 and loop.samples == 10, loop.message


def test_set_changes_the_plant_and_derived_parameters_follow():
    text = lq_text(RK4_PLANT).replace("mass = 1.0", 'mass = 1.0\nweight = "9.81*mass"')
    problem = load_problem(_tmp_file(text), ["mpc.plant.parameters.mass=1.25"])
    plant = Plant(api.prepare(problem), problem)
    assert plant.parameters == {"mass": 1.25, "weight": pytest.approx(9.81 * 1.25)}
    assert problem.mpc.plant.parameters == {"mass": 1.25}
    # the model keeps the file's values
    np.testing.assert_array_equal(plant.p_model[:2], [1.0, 9.81])
