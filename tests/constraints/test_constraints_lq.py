"""A hard terminal equality on an LQ problem against its KKT system (numpy linear algebra)."""

import numpy as np
import pytest

from tests.constraints.constraint_reference import DiscreteDoubleIntegrator
from mpdopt_cli import api
from mpdopt_cli.spec import problem_from_dict

T, N = 1.0, 20
QX = [[1.0, 0.0], [0.0, 0.1]]


def double_integrator(method: str, **extra) -> dict:
    return {
        "name": "di-terminal",
        "states": ["x", "v"], "controls": ["u"],
        "initial": {"x": 0, "v": 0},
        "phases": [{
            "duration": T, "steps": N,
            "dynamics": {"x": "v", "v": "u"},
            "cost": {"Qx": [1.0, 0.1], "Qu": 1.0},
            "point_constraint": {"f": ["x - 1", "v"], "Q": 1e3, "hard": True},
        }],
        "solver": {"method": method, "backend": "numpy", "constraint_tol": 1e-11,
                   "gtol": 1e-10, **extra},
    }


@pytest.mark.parametrize("method", ["lbfgs"])
def test_terminal_equality_matches_kkt(method):
    ref = DiscreteDoubleIntegrator(T, N, [0, 0], QX, 1.0)
    U_star, nu = ref.kkt_terminal([1.0, 0.0])
    result = api.solve(problem_from_dict(double_integrator(method)))
    assert result.success, result.message
    U = result.u[:-1, 0]
    assert np.max(np.abs(U - U_star)) < 1e-8, np.max(np.abs(U - U_star))
    assert abs(result.cost - ref.cost(U_star)) < 1e-8
    # the hard point's ½fᵀQf is not in J: cost is section 2's J alone
    assert result.phases[0].point_cost == 0.0
    assert result.constraint_violation <= 1e-11
    # the multipliers are the KKT multipliers, in J per unit of f
    lam = [e["multiplier"][0] for e in result.constraints]
    assert np.allclose(lam, nu, rtol=1e-5, atol=1e-6), (lam, nu)
    assert result.outer_iterations >= 1 and not result.penalty_capped


def test_warm_start_reuses_multipliers():
    problem = problem_from_dict(double_integrator("lbfgs"))
    prep = api.prepare(problem)
    first = api.solve(prep)
    again = api.solve(prep, init=first)
    assert again.success, again.message
    # started at the solution with its multipliers: one outer iteration, few steps
    assert again.outer_iterations == 1
    assert again.nit <= 2
    assert abs(again.cost - first.cost) < 1e-9


def test_warm_start_from_a_results_folder_reuses_multipliers(tmp_path):
    """`--init DIR`: the multipliers come back from constraints.csv and the
    scales and penalties from summary.json, so the warm start is as good as
    the API's; with a state bound (many nodes) and a hard end point."""
    from mpdopt_cli import read_results, write_results
    spec = double_integrator("lbfgs")
    spec["state_bounds"] = {"v": [-np.inf, 1.6]}
    prep = api.prepare(problem_from_dict(spec))
    first = api.solve(prep)
    assert first.success, first.message
    write_results(first, tmp_path / "run", figures=False)
    back = read_results(tmp_path / "run")
    state, saved = first.constraint_state, back.constraint_state
    assert saved is not None and saved.names == state.names
    for a, b in zip(saved.lam, state.lam):
        assert np.allclose(a, b, rtol=1e-12, atol=1e-300)
    assert np.array_equal(saved.penalty, state.penalty)
    again = api.solve(prep, init=back)
    assert again.success, again.message
    assert again.outer_iterations == 1 and again.nit <= 2
    assert abs(again.cost - first.cost) < 1e-9


def test_restarted_layout_gets_the_constraints_on_its_grid():
    """A layout from Layout.restart (other steps, start state and time) is solved with
    the constraints on its own nodes: the terminal equality holds from there too."""
    problem = problem_from_dict(double_integrator("lbfgs"))
    prep = api.prepare(problem)
    original = prep.layout
    prep.layout = original.restart(x0=[0.2, 0.1], t0=0.25, steps=[12], durations=[0.75])
    assert prep.layout.node_terms is None
    result = api.solve(prep)
    assert result.success, result.message
    assert result.method == "lbfgs"
    assert len(result.t) == 13 and abs(result.t[0] - 0.25) < 1e-15
    assert np.allclose(result.x[-1], [1.0, 0.0], atol=1e-9)
    ref = DiscreteDoubleIntegrator(0.75, 12, [0.2, 0.1], QX, 1.0)
    U_star, _ = ref.kkt_terminal([1.0, 0.0])
    assert np.max(np.abs(result.u[:-1, 0] - U_star)) < 1e-8
    assert prep.layout.node_terms is not None and original.node_terms is not None


def test_without_hard_constraints_nothing_changes():
    """hard = false (the default) keeps the penalty ½fᵀQf in J and no node terms."""
    data = double_integrator("lbfgs")
    data["phases"][0]["point_constraint"]["hard"] = False
    prep = api.prepare(problem_from_dict(data))
    assert prep.hard is None and prep.layout.node_terms is None
    result = api.solve(prep, max_iter=3)
    assert result.constraints is None and result.constraint_violation is None
    assert result.outer_iterations == 0 and result.phases[0].point_cost > 0
