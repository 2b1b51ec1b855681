"""The stagewise Newton method (ddp) with hard constraints.

The constrained ddp solve against the L-BFGS one and the KKT solution
(independent numpy linear algebra, ``tests/constraints/constraint_reference``);
the augmented terms' second derivatives against finite differences of their
own gradient; the ddp Newton step against the Newton step of the full
Hessian of the augmented J (complex-step Hessian-vector products of the
sweep), so the Newton step with constraints is a Newton step.
"""

import numpy as np
import pytest

from tests.constraints.constraint_reference import DiscreteDoubleIntegrator
from tests.constraints.test_constraints_bounds import bryson_denham
from tests.constraints.test_constraints_lq import QX, double_integrator
from tests.constraints.test_constraints_lq import N as N_LQ
from tests.constraints.test_constraints_lq import T as T_LQ

from tests.backends.reference_kernels import reference_module
from mpdopt_cli import api
from mpdopt_cli.ddp import method as ddp
from mpdopt_cli.spec import problem_from_dict


def _tight(problem: dict) -> dict:
    problem["solver"].update(constraint_tol=1e-10, gtol=1e-10)
    return problem


@pytest.mark.parametrize("build", [double_integrator, bryson_denham],
                         ids=["lq-terminal-equality", "state-bounded"])
def test_ddp_equals_lbfgs(build):
    results = {m: api.solve(problem_from_dict(_tight(build(m)))) for m in ("ddp", "lbfgs")}
    for method, r in results.items():
        assert r.success, (method, r.message)
        assert r.method == method
        assert r.constraint_violation <= 1e-10
    a, b = results["ddp"], results["lbfgs"]
    assert abs(a.cost - b.cost) < 1e-8, (a.cost, b.cost)
    assert np.max(np.abs(a.u - b.u)) < 1e-6
    # Newton steps: far fewer inner iterations than L-BFGS
    assert a.nit < b.nit


def test_ddp_terminal_equality_matches_kkt():
    ref = DiscreteDoubleIntegrator(T_LQ, N_LQ, [0, 0], QX, 1.0)
    U_star, nu = ref.kkt_terminal([1.0, 0.0])
    result = api.solve(problem_from_dict(_tight(double_integrator("ddp"))))
    assert result.success, result.message
    assert np.max(np.abs(result.u[:-1, 0] - U_star)) < 1e-8
    assert abs(result.cost - ref.cost(U_star)) < 1e-8
    lam = [e["multiplier"][0] for e in result.constraints]
    assert np.allclose(lam, nu, rtol=1e-5, atol=1e-6), (lam, nu)


def test_auto_picks_ddp_with_hard_constraints():
    prep = api.prepare(problem_from_dict(double_integrator("auto")))
    assert prep.layout.node_terms is not None
    assert ddp.applicable(prep.layout) is None
    assert prep.method == "ddp"


def _nonlinear() -> dict:
    """Two phases of a damped pendulum (one body), a nonlinear path constraint in
    x and u in both, a state bound and a hard point constraint at the switch
    and at the end: every kind of node the augmented terms have."""
    phase = {"duration": 0.6, "steps": 6,
             "dynamics": {"x": "v", "v": "u - sin(x) - 0.1*v"},
             "cost": {"Qx": [1.0, 0.1], "Qu": 1.0},
             "path_constraints": [{"expr": "x*u + 0.5*v**2 + sin(u)", "lower": -0.2,
                                   "upper": 0.3}]}
    return {
        "name": "pendulum-hard",
        "states": ["x", "v"], "controls": ["u"],
        "initial": {"x": 0.3, "v": 0.0},
        "state_bounds": {"v": [-0.4, 0.4]},
        "phases": [{**phase, "name": "a",
                    "point_constraint": {"f": ["x*v - 0.02"], "Q": 10.0, "hard": True}},
                   {**phase, "name": "b",
                    "point_constraint": {"f": ["x - 0.5", "v"], "Q": 10.0, "hard": True}}],
        "solver": {"method": "ddp", "backend": "numpy"},
    }


@pytest.fixture(scope="module")
def nonlinear():
    """The prepared problem with nonzero multipliers, so that some nodes are active
    and some are not, and a control path that makes the path constraint bind."""
    prep = api.prepare(problem_from_dict(_nonlinear()))
    layout = prep.layout
    hook = layout.node_terms
    rng = np.random.default_rng(3)
    for k, lam in enumerate(hook.state.lam):
        hook.state.lam[k] = rng.uniform(-1.0, 1.0, lam.shape)
    hook.state.penalty[:] = rng.uniform(5.0, 20.0, hook.state.penalty.shape)
    w = 0.6 * np.sin(np.arange(layout.size) * 1.3) + 0.2
    return prep, w


def test_node_hessian_against_differences_of_the_gradient(nonlinear):
    prep, w = nonlinear
    layout = prep.layout
    hook = layout.node_terms
    U, T = layout.split(w)
    X = layout.evaluate(w, gradient=False).states
    times = layout.backend.node_times(T)
    p = layout.p
    n, m = X[0].shape[1], U[0].shape[1]
    hess = hook.hessian(X, U, times, p)
    eps = 1e-6
    active = 0
    for i, N in enumerate(layout.steps):
        for k in range(N + 1):
            uk = min(k, N - 1)  # the last node's input is the last step's

            def grad(dv, _i=i, _k=k, _uk=uk):
                Xs = [x.copy() for x in X]
                Us = [u.copy() for u in U]
                Xs[_i][_k] += dv[:n]
                Us[_i][_uk] += dv[n:]
                t = hook(Xs, Us, times, p)
                return np.concatenate([t.dx[_i][_k], t.du[_i][_uk]])

            fd = np.array([(grad(e * eps) - grad(-e * eps)) / (2 * eps)
                           for e in np.eye(n + m)]).T
            H = hess[i][k].copy()
            # du at the input row also holds the other node that uses that input:
            # node N - 1 and node N share U_{N-1}, both add to its uu block
            if k == N - 1:
                H[n:, n:] += hess[i][N][n:, n:]
            elif k == N:
                H[n:, n:] += hess[i][N - 1][n:, n:]
            assert np.allclose(H, fd, rtol=1e-6, atol=1e-6), (i, k, H, fd)
            active += bool(np.any(hess[i][k]))
    assert active >= 4


def test_newton_step_is_the_newton_step_of_the_augmented_j(nonlinear):
    """One Riccati pass with the node terms = −(∇²J + δI)⁻¹∇J of the augmented J."""
    prep, w = nonlinear
    layout = prep.layout
    g = layout.fun(w)[1]
    Hfull = np.array([layout.hessp(w, e) for e in np.eye(layout.size)])
    Hfull = 0.5 * (Hfull + Hfull.T)
    # the shift δ of ddp's inertia correction, where this point's Hessian is not convex
    delta = max(0.0, 1.0 - float(np.min(np.linalg.eigvalsh(Hfull))))
    newton = -np.linalg.solve(Hfull + delta * np.eye(layout.size), g)

    kern = ddp.stagewise_for(layout)
    K, m, n = int(kern.offs[-1]), layout.m, layout.model.n
    U = np.ascontiguousarray(w.reshape(K, m))
    X = np.zeros((kern.nodes, n))
    T = layout.durations_of(np.zeros(0))
    p = np.ascontiguousarray(layout.p, float)
    inf = np.full(m, np.inf)
    kern.kff[:] = 0.0
    kern.Kfb[:] = 0.0
    f = kern.rollout(U.copy(), X, 0.0, T, p, -inf, inf, U, X)
    terms = ddp._NodeTerms(layout, kern)
    f += terms.cost(X, U, T, p)
    assert abs(f - layout.fun(w)[0]) < 1e-10 * max(1.0, abs(f))
    gu = terms.data(U, X, T, p).copy()
    assert np.allclose(gu.reshape(-1), g, rtol=1e-9, atol=1e-11)
    ok, _, _ = kern.riccati(U, delta, -inf, inf)
    assert ok
    # the step on the linearised dynamics: δu_k = k_k + K_k δx_k, δx_0 = 0
    du = np.zeros((K, m))
    for i in range(len(layout.steps)):
        a, b = int(kern.offs[i]), int(kern.offs[i + 1])
        dx = np.zeros(n) if i == 0 else dx
        for k in range(a, b):
            du[k] = kern.kff[k] + kern.Kfb[k][:, :n] @ dx
            dx = kern.A[k][:n, :n] @ dx + kern.B[k][:n] @ du[k]
    assert np.allclose(du.reshape(-1), newton, rtol=1e-7, atol=1e-9), (du.reshape(-1), newton)


def test_seeded_stage_data_matches_its_complex_step_reference(nonlinear):
    """The node seeds enter the real kernel's adjoint as they do the reference's."""
    prep, w = nonlinear
    layout = prep.layout
    kern = ddp.stagewise_for(layout)
    K, m, n = int(kern.offs[-1]), layout.m, layout.model.n
    U = np.ascontiguousarray(w.reshape(K, m))
    X = np.zeros((kern.nodes, n))
    T = layout.durations_of(np.zeros(0))
    p = np.ascontiguousarray(layout.p, float)
    inf = np.full(m, np.inf)
    kern.rollout(U.copy(), X, 0.0, T, p, -inf, inf, U, X)
    seed = np.random.default_rng(5).normal(size=(kern.nodes, n))
    outs = []
    for kernel in (kern.module.stage_data_real_seeded, reference_module(kern).stage_data_seeded):
        bufs = [np.zeros_like(a) for a in (kern.A, kern.B, kern.H, kern.gu, kern.g_aug)]
        bufs[0][:] = kern.A  # the durations' rows (none here) as the kernels keep them
        lam = kernel(X, U, p, T, kern.offs, *bufs, 0.0, seed)
        outs.append((lam, *bufs))
    for a, b in zip(*outs):
        assert np.allclose(a, b, rtol=1e-9, atol=1e-9)
    # and the seed matters: the unseeded gradient differs
    plain = [np.zeros_like(a) for a in (kern.A, kern.B, kern.H, kern.gu, kern.g_aug)]
    kern.module.stage_data_real(X, U, p, T, kern.offs, *plain)
    assert not np.allclose(plain[3], outs[0][4])
