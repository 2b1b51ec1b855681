"""Layout.restart: the same compiled problem started from another state, time and grid.

Reference: a fresh problem file written with those values (the initial
state, the step counts and durations, and the start time through a
parameter ``t0p`` in every expression's ``t + t0p``), compiled and solved
on its own.  A restarted solve must be that solve: the same J and the same
controls, for both a line-search method and ddp, on both backends, and no
numba compilation may happen for a restart.
"""

import copy

import numpy as np
import pytest

from tests.helpers import prepared, random_w
from mpdopt_cli.api import solve


def problem(t0p=0.0, x0=(0.4, -0.2), steps=(6, 5), durations=(0.7, 0.6), smoothing=False):
    """A nonlinear, time-dependent 2-phase problem; ``t`` appears as t + t0p."""
    tt = "(t + t0p)"
    data = {
        "name": "restart-check",
        "states": ["th", "w"],
        "controls": ["u"],
        "parameters": {"a": 1.3, "t0p": float(t0p)},
        "initial": {"th": float(x0[0]), "w": float(x0[1])},
        "phases": [
            {"name": "p1", "duration": float(durations[0]), "steps": int(steps[0]),
             "dynamics": {"th": "w", "w": f"-a*sin(th) - 0.1*w + u*cos({tt})"},
             "cost": {"Qx": [1.0, 0.5], "Qu": 0.3, "running": f"exp(-{tt})*u**2*th**2"},
             "point_constraint": {"f": ["th - 0.3", f"w + 0.1*{tt}"], "Q": 5.0}},
            {"name": "p2", "duration": float(durations[1]), "steps": int(steps[1]),
             "dynamics": {"th": "w", "w": f"u - th**3 + sin({tt})*w"},
             "cost": {"Qx": 0.4, "Qu": 0.2, "terminal": f"th*w*{tt}"},
             "point_constraint": {"f": ["th", "w*u"], "Q": 8.0}},
        ],
        "solver": {"max_iter": 400, "gtol": 1e-12},
    }
    if smoothing:
        data["smoothing"] = {"enabled": True, "initial": {"u": 0.3}, "Qv": 0.05}
    return data


START = dict(x0=(0.1, 0.35), t0=0.8, steps=(4, 9), durations=(0.5, 0.9))


def restarted(backend, smoothing=False):
    prep = prepared(problem(smoothing=smoothing), backend)
    x0 = np.array(START["x0"])
    if smoothing:
        x0 = np.append(x0, 0.3)  # the control state's start value
    prep.layout = prep.layout.restart(x0=x0, t0=START["t0"], steps=list(START["steps"]),
                                      durations=list(START["durations"]))
    fresh = prepared(problem(t0p=START["t0"], x0=START["x0"], steps=START["steps"],
                             durations=START["durations"], smoothing=smoothing), backend)
    return prep, fresh


@pytest.mark.parametrize("smoothing", [False, True])
def test_restarted_evaluation_is_the_fresh_problem(smoothing):
    """J and its gradient at the same w, numpy and numba (one sweep, no optimiser)."""
    for backend in ("numpy", "numba"):
        prep, fresh = restarted(backend, smoothing)
        assert prep.layout.size == fresh.layout.size == sum(START["steps"])
        assert prep.layout.steps == list(START["steps"])
        w = random_w(fresh, seed=1)
        J0, g0 = fresh.layout.fun(w)
        J1, g1 = prep.layout.fun(w)
        assert J1 == pytest.approx(J0, rel=1e-13)
        assert np.max(np.abs(g1 - g0)) <= 1e-12 * np.max(np.abs(g0))
        assert prep.layout.cost(w) == pytest.approx(J0, rel=1e-13)
        ev = prep.layout.evaluate(w)
        times = prep.layout.backend.node_times(np.array(START["durations"]))
        assert times[0][0] == START["t0"]
        assert times[1][-1] == pytest.approx(START["t0"] + sum(START["durations"]), rel=1e-15)
        np.testing.assert_array_equal(ev.states[0][0], prep.layout.backend.x0)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
@pytest.mark.parametrize("method", ["lbfgs", "ddp"])
def test_restarted_solve_is_the_fresh_problem(method, backend):
    prep, fresh = restarted(backend)
    w0 = fresh.layout.initial()
    r1 = solve(prep, method=method, init=w0.copy())
    r0 = solve(fresh, method=method, init=w0.copy())
    assert r0.success and r1.success
    assert r1.cost == pytest.approx(r0.cost, rel=1e-10, abs=1e-12)
    assert np.max(np.abs(r1.w - r0.w)) <= 1e-10 * max(1.0, np.max(np.abs(r0.w)))
    # the restarted layout is a different problem from the model's own
    base = prepared(problem(), backend)
    assert base.layout.size != prep.layout.size


def _signatures(*modules):
    out = {}
    for mod in modules:
        for name, f in vars(mod).items():
            sig = getattr(f, "signatures", None)
            if sig is not None:
                out[f"{mod.__name__}.{name}"] = len(sig)
    return out


@pytest.mark.parametrize("method", ["lbfgs", "ddp"])
def test_a_restart_compiles_nothing(method):
    """The start state, start time, step counts and durations are run-time
    inputs of every compiled kernel: a restarted solve adds no signature."""
    from mpdopt_cli.ddp.riccati import sized_riccati
    from mpdopt_cli.ddp.method import stagewise_for

    prep = prepared(problem(), "numba")
    solve(prep, method=method)
    modules = [prep.backend.module]
    if method == "ddp":
        kern = stagewise_for(prep.layout)
        modules.append(kern.module)
    before = _signatures(*modules)
    riccati_before = len(sized_riccati(2, 1).signatures)
    assert sum(before.values()) > 0
    base = prep.layout
    for x0, t0, steps in (((0.1, 0.35), 0.8, [4, 7]), ((0.2, 0.0), 1.25, [9, 3])):
        prep.layout = base.restart(x0=np.array(x0), t0=t0, steps=steps, durations=[0.5, 0.9])
        r = solve(prep, method=method, init=prep.layout.initial())
        assert np.isfinite(r.cost)
        if method == "ddp":
            assert stagewise_for(prep.layout).module is kern.module
            assert stagewise_for(prep.layout) is not kern  # its own buffers
    assert _signatures(*modules) == before
    assert len(sized_riccati(2, 1).signatures) == riccati_before


def test_restart_keeps_the_original_and_checks_its_arguments():
    prep = prepared(problem(), "numpy")
    lay = prep.layout
    w = random_w(prep, seed=2)
    J = lay.fun(w)[0]
    new = lay.restart(x0=np.array([0.1, 0.2]), t0=0.5)
    assert new.size == lay.size and new is not lay
    assert new.fun(w)[0] != J
    assert lay.fun(w)[0] == J  # the original is unchanged
    assert lay.backend.t0 == 0.0 and new.backend.t0 == 0.5
    # defaults are the model's own start, not the layout's
    again = new.restart()
    assert again.fun(w)[0] == pytest.approx(J, rel=1e-15)
    with pytest.raises(ValueError, match="x0"):
        lay.restart(x0=np.zeros(3))
    with pytest.raises(ValueError, match="steps"):
        lay.restart(steps=[3])
    with pytest.raises(ValueError, match="steps"):
        lay.restart(steps=[3, 0])
    with pytest.raises(ValueError, match="durations"):
        lay.restart(durations=[0.5, -1.0])


def test_restart_with_optimised_durations_under_a_horizon():
    """Durations at run time: with a horizon the restarted one is their sum."""
    data = problem()
    for ph in data["phases"]:
        ph["optimize_duration"] = True
        ph["duration_bounds"] = [0.1, 2.0]
    data["horizon"] = 1.3
    fresh_data = copy.deepcopy(data)
    fresh_data["horizon"] = 1.0
    fresh_data["parameters"]["t0p"] = 0.3
    fresh_data["phases"][0]["duration"], fresh_data["phases"][1]["duration"] = 0.4, 0.6
    prep = prepared(data, "numpy")
    new = prep.layout.restart(t0=0.3, durations=[0.4, 0.6])
    fresh = prepared(fresh_data, "numpy")
    assert new.horizon == pytest.approx(1.0)
    w = random_w(fresh, seed=3)
    w[new.n_controls:] = new.project(w[new.n_controls:])[0]
    J0, g0 = fresh.layout.fun(w)
    J1, g1 = new.fun(w)
    assert J1 == pytest.approx(J0, rel=1e-13)
    assert np.max(np.abs(g1 - g0)) <= 1e-12 * np.max(np.abs(g0))


def test_lockstep_batches_restarted_members_of_other_grids():
    """Lock-step members restarted onto other grids are batched by grid, each
    row the member's own sweep (start state and time included)."""
    from mpdopt_cli.backends import lockstep

    prep = prepared(problem(), "numpy")
    with lockstep.session() as session:
        a = session.backend(prep.compiled)
        b = a.restarted(x0=np.array([0.1, 0.35]), t0=0.8, steps=[4, 9])
        c = a.restarted(x0=np.array([0.3, 0.0]), t0=0.2)
        requests, alone = [], []
        for k, be in enumerate((a, b, c)):
            lay = prep.layout.restart(x0=be.x0, t0=be.t0, steps=be.steps)
            U, T = lay.split(random_w(prepared(problem(steps=be.steps), "numpy"), seed=k))
            requests.append(lockstep._Request(U, T, prep.compiled.p, be.x0, True, be.t0))
            alone.append(lay.backend.evaluate(U, T, prep.compiled.p))
        out = a.group._evaluate(requests)
    for ev, ref in zip(out, alone):
        assert ev.cost == pytest.approx(ref.cost, rel=1e-14)
        for g, h in zip(ev.grad_u + [ev.grad_T], ref.grad_u + [ref.grad_T]):
            np.testing.assert_allclose(g, h, rtol=1e-13, atol=1e-14)
