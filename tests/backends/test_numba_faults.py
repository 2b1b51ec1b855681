"""Numeric failures inside compiled code are solver failures, as on the reference.

A division by zero in a generated kernel (a parameter of 0 under ``1/p``, the
derivative of ``sqrt`` at 0 or of ``asin`` at 1, a mass matrix that becomes
singular along the trajectory) used to raise ``ZeroDivisionError`` out of
numba.  The kernels follow numpy's error model now: the values become inf or
NaN, the sweeps' finiteness checks see them, and the solve ends with status 2
and its partial result, naming the phase and time where the state stopped
being finite.  Each case is checked against the numpy backend, which always
had that behaviour: the same status, message and failure point.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from mpdopt_cli import solve
from mpdopt_cli.cli import app
from mpdopt_cli.spec import problem_from_dict


def _problem(backend: str, method: str, *, dynamics=None, descriptor=None,
             parameters=None, initial=(1.0, 0.0), steps: int = 8) -> dict:
    phase = {"name": "move", "duration": 1.0, "steps": steps,
             "cost": {"Qx": [1.0, 1.0], "Qu": 0.1}}
    if descriptor is not None:
        phase["descriptor"] = descriptor
    else:
        phase["dynamics"] = dynamics
    data = {"name": "numeric-fault", "states": ["x", "v"], "controls": ["u"],
            "initial": {"x": initial[0], "v": initial[1]}, "phases": [phase],
            "solver": {"method": method, "backend": backend, "max_iter": 20}}
    if parameters:
        data["parameters"] = parameters
    return data


CASES = {
    # the state is not finite from the first step on
    "1/p with p = 0": dict(dynamics={"x": "v + 1/p", "v": "u"}, parameters={"p": 0.0}),
    # x = 0.5 - t exactly on the mesh (h = 1/8): E = diag(1, x) is singular at t = 0.5
    "singular mass matrix": dict(descriptor={"mass_matrix": [["1", "0"], ["0", "x"]],
                                             "rhs": ["-1", "u"]}, initial=(0.5, 0.0)),
    # f finite, ∂f/∂x = 1/(2 sqrt(x)) infinite at the start: the gradient is not finite
    "sqrt at 0": dict(dynamics={"x": "sqrt(x) + v", "v": "u"}, initial=(0.0, 0.0)),
    # ∂f/∂x = 1/sqrt(1 - x²) at x = 1, then asin(x > 1) is NaN
    "asin at 1": dict(dynamics={"x": "asin(x)", "v": "u"}, initial=(1.0, 0.0)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_division_by_zero_is_a_solver_failure_like_the_reference(case):
    ref = solve(problem_from_dict(_problem("numpy", "lbfgs", **CASES[case])))
    res = solve(problem_from_dict(_problem("numba", "lbfgs", **CASES[case])))
    assert ref.status == 2 and not ref.success  # the reference's behaviour, unchanged
    assert res.status == 2 and not res.success
    assert res.message == ref.message
    assert res.failure == ref.failure
    assert res.x.shape == ref.x.shape  # the partial result is there


def test_failure_names_phase_and_time():
    res = solve(problem_from_dict(_problem("numba", "lbfgs", **CASES["singular mass matrix"])))
    # the last stage of step 3 reaches x = 0: node 4 (t = 0.5) is the first non-finite one
    assert res.failure["phase"] == "move" and res.failure["time"] == 0.5
    assert "not finite from t = 0.5 s in phase 'move'" in res.message


def test_default_method_kernels_too():
    """The default method's kernels (stage data, Riccati, rollout) on the same error model."""
    res = solve(problem_from_dict(_problem("numba", "auto", **CASES["1/p with p = 0"])))
    assert res.method == "ddp"
    assert res.status == 2 and res.failure["phase"] == "move"


def test_command_line_writes_the_partial_result(tmp_path):
    data = _problem("numba", "auto", **CASES["1/p with p = 0"])
    path = tmp_path / "fault.yaml"
    path.write_text(yaml.safe_dump(data))
    mpdopt = Path(sys.executable).parent / "mpdopt"
    # check accepts the file (the fault is in its numbers, seen only by a
    # solve); in this process: the command line's start is the solve's part
    check = CliRunner().invoke(app, ["check", str(path)])
    assert check.exit_code == 0, check.output[-2000:]
    proc = subprocess.run([str(mpdopt), "solve", str(path), "--out", str(tmp_path / "r"),
                           "--quiet"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["status"] == 2 and summary["failure"]["phase"] == "move"
