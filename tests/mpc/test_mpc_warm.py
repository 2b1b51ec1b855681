"""The warm start of a sample: the shifted plan, or its feedback rollout, whichever has the lower J."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from mpdopt_cli import api
from mpdopt_cli.mpc import run_mpc
from mpdopt_cli.mpc import controller as controller_module
from mpdopt_cli.mpc.controller import Controller, _split, restart
from mpdopt_cli.spec import load_problem
from tests.mpc.mpc_problems import lq_text, write

# A heavier plant and a push: the measured state leaves the plan at once.
MISMATCH = ('[mpc]\nsample_time = 0.4\nmax_iter = 10\n[mpc.plant]\nintegrator = "rk4"\n'
            'parameters = { mass = 1.5 }\ndisturbance = { v = "-0.3" }\n')


@pytest.fixture
def feedback_warm(monkeypatch):
    """The feedback rollout as a warm-start candidate (off by default)."""
    monkeypatch.setattr(controller_module, "WARM_FEEDBACK", True)


@pytest.fixture(scope="module")
def ddp(tmp_path_factory):
    """The LQ double integrator solved by ddp (gains), its prepared problem and controller."""
    text = lq_text(MISMATCH).replace('method = "lbfgs"', 'method = "ddp"')
    problem = load_problem(write(tmp_path_factory.mktemp("warm"), text))
    prep = api.prepare(problem)
    controller = Controller(prep, problem, [0])
    plan, _ = controller.solve(np.array([1.0, 0.0]), 0.0, 0, 0, None)
    assert plan is not None and plan.gains is not None
    return problem, prep, controller, plan


def _sample(controller, t_s, step):
    """The sample's restarted prepared problem and horizon, as Controller.solve builds them."""
    first, steps, durations = controller.horizon_of(t_s, 0, step)
    return first, steps, durations


def _restarted(prep, y, t_s, steps, durations):
    out = copy.copy(prep)
    out.layout = restart(prep.layout, x0=y, t0=t_s, steps=steps, durations=durations)
    return out


def _cost(prep, U, steps, durations):
    """J of the controls, by the backend's own sweep (not the controller's rollout)."""
    return api.evaluate_controls(prep, _split(U, steps), np.asarray(durations, float))


@pytest.mark.parametrize("scale", [1.0, -40.0])
def test_the_warm_start_is_the_candidate_of_lower_cost(ddp, scale, feedback_warm):
    # scale 1: the plan's own gains (the rollout pulls the offset state back);
    # scale -40: gains that push it away, so the shifted plan must be kept.
    problem, prep, controller, plan = ddp
    warm = plan.shifted(2)  # Ts = 0.4 on steps of 0.2 s
    warm.gains = warm.gains * scale
    y = warm.X[0] + np.array([0.15, -0.3])  # where the heavier plant went instead
    first, steps, durations = _sample(controller, 0.4, 2)
    sample = _restarted(prep, y, 0.4, steps, durations)
    chosen, which = controller.choose_warm(sample, y, 0.4, first, steps, durations, warm)
    bounds = api.decision_bounds(sample)
    U_fb = controller._feedback_rollout(sample, y, 0.4, first, steps, durations, warm, bounds)
    J_open = _cost(sample, warm.U, steps, durations).cost
    ev_fb = _cost(sample, U_fb, steps, durations)
    # the rollout is u_k = U_k + K_k (x_k - X_k) on the states the backend integrates
    x = np.vstack(ev_fb.states)[:-1]
    expect = warm.U[:len(x)] + np.einsum("kmn,kn->km", warm.gains[:len(x)], x - warm.X[:len(x)])
    np.testing.assert_allclose(U_fb, expect, rtol=1e-9, atol=1e-9)
    J_chosen = _cost(sample, chosen.U, steps, durations).cost
    assert J_chosen == pytest.approx(min(J_open, ev_fb.cost), rel=1e-12)
    assert which == ("feedback" if ev_fb.cost < J_open else "shifted")
    assert which == ("feedback" if scale > 0 else "shifted"), (J_open, ev_fb.cost)
    np.testing.assert_allclose(controller.last_warm_costs, (J_open, ev_fb.cost), rtol=1e-9)


def test_same_problem_same_closed_loop_with_the_feedback_warm_start(ddp, feedback_warm,
                                                                    monkeypatch):
    problem, prep, _, _ = ddp
    chosen = []
    real = Controller.choose_warm

    def spy(self, *args):
        out = real(self, *args)
        chosen.append(out[1])
        return out

    monkeypatch.setattr(Controller, "choose_warm", spy)
    runs = [run_mpc(problem, prep=prep, replay=False) for _ in range(2)]
    assert runs[0].status == 0, runs[0].message
    assert "feedback" in chosen  # the rollout was taken, and is deterministic
    np.testing.assert_array_equal(runs[0].x, runs[1].x)
    np.testing.assert_array_equal(runs[0].u, runs[1].u)


def test_without_gains_the_closed_loop_is_the_shifted_plans(tmp_path, monkeypatch,
                                                           feedback_warm):
    # lbfgs leaves no gains: the loop is the one the shifted plan alone gives
    problem = load_problem(write(tmp_path, lq_text(MISMATCH)))
    prep = api.prepare(problem)
    chosen = []
    real = Controller.choose_warm

    def spy(self, *args):
        out = real(self, *args)
        chosen.append(out[1])
        return out

    monkeypatch.setattr(Controller, "choose_warm", spy)
    with_fb = run_mpc(problem, prep=prep, replay=False)
    monkeypatch.setattr(controller_module, "WARM_FEEDBACK", False)
    without = run_mpc(problem, prep=prep, replay=False)
    assert with_fb.status == 0, with_fb.message
    assert chosen and set(chosen) == {"shifted"}
    np.testing.assert_array_equal(with_fb.x, without.x)
    np.testing.assert_array_equal(with_fb.u, without.u)
