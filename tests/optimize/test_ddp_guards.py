"""The stagewise Newton method (ddp) with hard constraints on optimised durations, and guards.

Node k of phase i sits at t_{i,k} = t_start,i + k T_i/N_i, so with the
durations as decisions a node term depends on T through its node time (and
through the state, as any term).  Checked on two problems, both with a
time-dependent, nonlinear path constraint and random multipliers and
penalties (so that some nodes are active and some are not):

* ``pendulum``: tests/optimize/test_ddp_constraints.py's two-phase damped
  pendulum without resets, its first duration a decision;
* ``guarded``: tests/optimize/test_ddp_resets.py's two phases, the first
  ended by a guard (its duration a decision, ``<phase>.guard`` and
  ``<phase>.guard_nonneg`` node terms), the second through the reset.

References independent of the stagewise kernels: finite differences of the
hook's own gradient (the node terms' second derivatives in t), the Newton
step of the complex-step Hessian of the augmented J, and the L-BFGS optimum.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from tests.optimize.test_ddp_constraints import _nonlinear
from tests.optimize.test_ddp_resets import PROBLEM, dense_hessian, newton_pair, nominal

from mpdopt_cli import api, solve
from mpdopt_cli.ddp import method as ddp
from mpdopt_cli.spec import problem_from_dict


def pendulum() -> dict:
    data = _nonlinear()
    data["phases"][0].update(optimize_duration=True, duration_bounds=[0.3, 3.0])
    # bounds that the end point x = 0.5, v = 0 (held by u = sin 0.5) leaves feasible
    data["phases"][0]["path_constraints"][0]["upper"] = 1.5
    data["phases"][1]["path_constraints"] = [
        {"expr": "x*u + 0.5*v**2 + sin(u) + 0.3*sin(2*t)*x", "lower": -0.2, "upper": 1.0}]
    del data["state_bounds"]
    return data


def guarded() -> dict:
    data = copy.deepcopy(PROBLEM)
    data["phases"][0].update(guard="y + 0.05*t - 0.3", duration_bounds=[0.3, 2.0])
    data["phases"][1]["path_constraints"] = [
        {"expr": "vy + 0.4*sin(3*t)*y - 0.3*t", "upper": 0.2}]
    return data


BUILDERS = {"pendulum": pendulum, "guarded": guarded}


def _randomised(prep, seed=3):
    """Random multipliers and penalties (in place), as in the middle of the outer loop."""
    state = prep.layout.node_terms.state
    rng = np.random.default_rng(seed)
    for k, lam in enumerate(state.lam):
        state.lam[k] = rng.uniform(-1.0, 1.0, lam.shape)
    state.penalty[:] = rng.uniform(5.0, 20.0, state.penalty.shape)


@pytest.fixture(scope="module", params=list(BUILDERS))
def prepared(request):
    prep = api.prepare(problem_from_dict(BUILDERS[request.param]()))
    return request.param, prep


def test_ddp_applies(prepared):
    _, prep = prepared
    layout = prep.layout
    assert layout.optimised_phases and layout.node_terms is not None
    assert ddp.applicable(layout) is None


def test_node_hessian_in_time_against_differences_of_the_gradient(prepared):
    """hessian(time=True) over (x, u, t) = central differences of (dx, du, dt)."""
    _, prep = prepared
    _randomised(prep)
    layout = prep.layout
    hook = layout.node_terms
    w = prep.layout.initial() + 0.3 * np.sin(np.arange(layout.size) * 0.7)
    U, T = layout.split(w)
    X = layout.evaluate(w, gradient=False).states
    times = layout.backend.node_times(T)
    p = layout.p
    n, m = X[0].shape[1], U[0].shape[1]
    hess = hook.hessian(X, U, times, p, time=True)
    plain = hook.hessian(X, U, times, p)
    eps = 1e-6
    timed = 0
    for i, N in enumerate(layout.steps):
        # without time, the same blocks
        assert np.array_equal(hess[i][:, :n + m, :n + m], plain[i])
        for k in range(N + 1):
            uk = min(k, N - 1)

            def grad(dv, _i=i, _k=k, _uk=uk):
                Xs = [x.copy() for x in X]
                Us = [u.copy() for u in U]
                ts = [t.copy() for t in times]
                Xs[_i][_k] += dv[:n]
                Us[_i][_uk] += dv[n:n + m]
                ts[_i][_k] += dv[-1]
                t = hook(Xs, Us, ts, p)
                return np.concatenate([t.dx[_i][_k], t.du[_i][_uk], [t.dt[_i][_k]]])

            fd = np.array([(grad(e * eps) - grad(-e * eps)) / (2 * eps)
                           for e in np.eye(n + m + 1)]).T
            H = hess[i][k].copy()
            # nodes N - 1 and N share the input U_{N-1}: both add to its uu block
            other = N if k == N - 1 else (N - 1 if k == N else None)
            if other is not None:
                H[n:n + m, n:n + m] += hess[i][other][n:n + m, n:n + m]
            assert np.allclose(H[-1], fd[-1], rtol=1e-6, atol=1e-6), (i, k)
            assert np.allclose(H[:, -1], fd[:, -1], rtol=1e-6, atol=1e-6), (i, k)
            timed += bool(np.any(hess[i][k][-1]))
    assert timed >= 1  # the time rows are not all zero


def test_gradient_with_node_times(prepared):
    """The node terms' time derivatives in the duration gradient (the sweep's gradient)."""
    _, prep = prepared
    _randomised(prep)
    layout = prep.layout
    w = layout.initial() + 0.3 * np.sin(np.arange(layout.size) * 0.7)
    J, g = nominal(layout, w)[-2:]
    J_ref, g_ref = layout.fun(w)
    assert J == pytest.approx(J_ref, rel=1e-13)
    assert np.max(np.abs(g - g_ref)) <= 1e-11 * np.max(np.abs(g_ref))


def test_newton_step_with_durations_is_the_newton_step_of_the_augmented_j(prepared):
    """One Riccati pass (durations as states, node terms with their node times)
    = −(H + δD)⁻¹g, H the complex-step Hessian of the augmented J; taken
    near the optimum's durations (see test_ddp_resets._point)."""
    _, prep = prepared
    layout = prep.layout
    opt = solve(prep, method="lbfgs", gtol=1e-6)  # (its own multipliers, not the layout's)
    _randomised(prep)
    w = opt.w + 0.1 * np.sin(np.arange(layout.size) * 1.1 + 2.0)
    H = dense_hessian(layout, w)
    assert np.all(np.isfinite(H))
    step, newton = newton_pair(layout, w)
    assert np.max(np.abs(step - newton)) <= 1e-8 * np.max(np.abs(newton))


def test_ddp_reaches_the_lbfgs_optimum(prepared):
    name, prep = prepared
    a = solve(prep, method="ddp")
    b = solve(prep, method="lbfgs")
    assert a.success and b.success, (a.message, b.message)
    assert a.method == "ddp"
    assert a.constraint_violation <= 1e-6 and b.constraint_violation <= 1e-6
    assert abs(a.cost - b.cost) <= 1e-7 * max(1.0, abs(b.cost)), (name, a.cost, b.cost)
    assert np.max(np.abs(a.w - b.w)) <= 1e-3


def test_auto_picks_ddp_for_a_guarded_problem():
    """A guard (node terms on an optimised duration) and a reset: "auto" runs ddp."""
    data = guarded()
    data["solver"]["method"] = "auto"
    prep = api.prepare(problem_from_dict(data))
    assert prep.layout.node_terms is not None and prep.layout.optimised_phases
    assert prep.method == "ddp"
