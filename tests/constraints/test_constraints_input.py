"""Hard constraints from the command line: bad input exits 2 naming the key, an
infeasible problem exits 1 naming the worst constraint, with results written."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mpdopt_cli.errors import ProblemError
from mpdopt_cli.spec import load_problem

MPDOPT = Path(sys.executable).parent / "mpdopt"

BASE = '''
name = "hard"
states = ["x", "v"]
controls = ["u"]
[initial]
x = 0
v = 0
[state_bounds]
x = [-inf, 0.5]
[[phases]]
name = "go"
duration = 1.0
steps = 10
[phases.dynamics]
x = "v"
v = "u"
[phases.cost]
Qu = 1
[[phases.path_constraints]]
expr = "v + 0.1*u"
lower = -2
upper = 2
[phases.point_constraint]
f = ["x - 0.3"]
Q = 1e3
hard = true
[solver]
method = "lbfgs"
backend = "numpy"
'''


def run_mpdopt(*args, cwd):
    return subprocess.run([str(MPDOPT), *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, env={**os.environ, "COLUMNS": "100"}, timeout=600)


CASES = [
    # (replace this, with this, message must contain, key path)
    ("x = [-inf, 0.5]", "x = [-inf, -0.5]", "violated at t = 0", "state_bounds.x"),
    ("lower = -2\nupper = 2\n", "", "at least one of `lower` and `upper`",
     "phases[0].path_constraints[0].upper"),
    ('expr = "v + 0.1*u"', 'expr = "vv + 0.1*u"', "did you mean 'v'",
     "phases[0].path_constraints[0].expr"),
    ("upper = 2", 'upper = "x"', "unknown name 'x'", "phases[0].path_constraints[0].upper"),
    ("upper = 2", "upper = -3", "lower <= upper", "phases[0].path_constraints[0].lower"),
    ("x = [-inf, 0.5]", "w = [-inf, 0.5]", "unknown state 'w'", "state_bounds.w"),
    ("x = [-inf, 0.5]", "x = [1.0, 0.5]", "lower <= upper", "state_bounds.x"),
    ("hard = true", "hard = 1", "", "phases[0].point_constraint.hard"),
    ("[solver]", "[solver]\nconstraint_tol = 0", "", "solver.constraint_tol"),
    ('expr = "v + 0.1*u"', 'expr = "3"', "the constant 3", "phases[0].path_constraints[0]"),
]


def solve_in_process(problem, out):
    """``mpdopt solve PROBLEM --out OUT`` through the command's own app, in this
    process: (exit code, stderr).  The same error boundary as the installed
    command, without a new interpreter's imports per case; the first case
    runs the real command (:func:`run_mpdopt`) too."""
    from typer.testing import CliRunner

    from mpdopt_cli.cli import app
    result = CliRunner().invoke(app, ["solve", str(problem), "--out", str(out)])
    # exit 2 comes only from the boundary's typer.Exit (a crash is exit 1)
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    return result.exit_code, result.stderr


@pytest.mark.parametrize("old,new,message,path", CASES,
                         ids=[c[3] + ":" + (c[2] or c[1][:20]) for c in CASES])
def test_bad_constraint_exits_2(tmp_path, old, new, message, path):
    assert old in BASE
    problem = tmp_path / "bad.toml"
    problem.write_text(BASE.replace(old, new, 1))
    if (old, new) == CASES[0][:2]:
        proc = run_mpdopt("solve", problem, "--out", tmp_path / "res", cwd=tmp_path)
        code, stderr = proc.returncode, proc.stderr
    else:
        code, stderr = solve_in_process(problem, tmp_path / "res")
    assert code == 2, stderr
    assert "Traceback" not in stderr
    assert "bad.toml" in stderr and f"`{path}`" in stderr, stderr
    assert message.lower() in stderr.lower(), stderr
    assert not (tmp_path / "res").exists()


def test_a_start_violation_a_decision_can_change_is_not_bad_input():
    """g depending on the control at node 0 is the solver's to fix (U_0 moves it)."""
    from mpdopt_cli import api
    from mpdopt_cli.spec import problem_from_dict
    data = {"name": "u-at-start", "states": ["x"], "controls": ["u"], "initial": {"x": 0},
            "phases": [{"duration": 1.0, "steps": 4, "dynamics": {"x": "u"},
                        "cost": {"Qu": 1.0},
                        "path_constraints": [{"expr": "x + u", "lower": 0.5}]}],
            "solver": {"backend": "numpy"}}
    prep = api.prepare(problem_from_dict(data))
    assert prep.hard is not None and prep.layout.node_terms is not None


def test_yaml_infinite_bounds(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text(
        "name: y\nstates: [x]\ncontrols: [u]\ninitial: {x: 0}\n"
        "state_bounds: {x: [-.inf, 1.5]}\n"
        "phases:\n  - duration: 1.0\n    steps: 3\n    dynamics: {x: u}\n"
        "    path_constraints:\n      - {expr: 'x*u', lower: -.inf, upper: 2}\n")
    problem = load_problem(path)
    assert problem.state_bounds["x"] == (float("-inf"), 1.5)
    assert problem.phases[0].path_constraints[0].lower == float("-inf")
    bad = tmp_path / "q.yaml"
    bad.write_text(path.read_text().replace("upper: 2", "upper: .nan"))
    with pytest.raises(ProblemError, match="nan") as info:
        load_problem(bad)
    assert info.value.path == "phases[0].path_constraints[0].upper"


def test_infeasible_problem_exits_1_naming_the_constraint(tmp_path):
    problem = tmp_path / "infeasible.toml"
    problem.write_text(BASE.replace('f = ["x - 0.3"]', 'f = ["x - 1"]'))
    out = tmp_path / "res"
    proc = run_mpdopt("solve", problem, "--out", out, "--quiet", cwd=tmp_path)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["converged"] is False
    message = summary["message"]
    # the worst constraint, its phase, the time and the violation
    worst = max(summary["constraints"], key=lambda e: e["max_violation"])
    assert f"'{worst['name']}'" in message, message
    assert f"violated by {worst['max_violation']:.3g}" in message
    assert summary["constraint_violation"] == worst["max_violation"] > 1e-3
    assert "phase 'go'" in message and "at t = " in message and "violated by" in message
    assert "infeasible" in message
    assert (out / "trajectory.csv").exists()


def test_feasible_problem_converges_within_tol(tmp_path):
    from mpdopt_cli import api
    problem = tmp_path / "ok.toml"
    problem.write_text(BASE)
    result = api.solve(load_problem(problem))
    assert result.success, result.message
    assert result.constraint_violation <= 1e-6
    names = [e["name"] for e in result.constraints]
    assert names == ["state_bounds.x", "go.path1", "go.point1"]
    assert abs(result.x[-1, 0] - 0.3) <= 1e-6
