"""Every example in problems/ solves with exit 0 through the real command.

Each run's trajectory.csv is read back and its controls re-integrated with
the reference (numpy) backend, independent of the compiled backend that
solved it: the states must match the CSV and the cost summary.json's J, to
1e-9 relative (both are the same RK4 in float64; the CSV holds 17 digits).

The results folders are kept under the session's base temporary folder,
``examples/<stem>``, where tests/problems/test_problems_table.py reads the
same summary.json instead of solving every example a second time.
"""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mpdopt_cli.api import Prepared, evaluate_controls
from mpdopt_cli.spec import load_problem

ROOT = Path(__file__).resolve().parents[2]
PROBLEMS = sorted((ROOT / "problems").glob("*.toml"))
MPDOPT = Path(sys.executable).with_name("mpdopt")


def run_mpdopt(*args, cwd, check=True, env=None):
    proc = subprocess.run([str(MPDOPT), *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, env={**os.environ, "COLUMNS": "100", **(env or {})},
                          timeout=600)
    if check and proc.returncode != 0:
        raise AssertionError(f"mpdopt {' '.join(map(str, args))} exited {proc.returncode}\n"
                             f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


def read_csv(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


@pytest.mark.slow
@pytest.mark.parametrize("path", PROBLEMS, ids=[p.stem for p in PROBLEMS])
def test_example_solves_and_reintegrates(path, tmp_path, tmp_path_factory):
    res = tmp_path_factory.getbasetemp() / "examples" / path.stem
    res.parent.mkdir(exist_ok=True)
    run_mpdopt("solve", path, "--out", res, "--quiet", cwd=tmp_path)
    summary = json.loads((res / "summary.json").read_text())
    assert summary["converged"] is True
    for name in ("cost.png", "states.png", "controls.png"):
        assert (res / name).stat().st_size > 1000

    header, rows = read_csv(res / "trajectory.csv")
    problem = load_problem(path)
    states, controls = problem.states, problem.controls
    smoothing = problem.smoothing_enabled
    assert header == (["t", "phase"] + states + controls
                      + ([f"{c}_rate" for c in controls] if smoothing else []))
    prep = Prepared(problem, "numpy")
    cols = {name: k for k, name in enumerate(header)}
    inputs, durations, start = [], [], 0
    for ph in summary["phases"]:
        block = rows[start:start + ph["steps"] + 1]
        start += ph["steps"] + 1
        assert {r[1] for r in block} == {ph["name"]}
        names = [f"{c}_rate" for c in controls] if smoothing else controls
        inputs.append(np.array([[float(r[cols[c]]) for c in names] for r in block[:-1]])
                      .reshape(ph["steps"], len(names)))
        durations.append(ph["t_end"] - ph["t_start"])
    assert start == len(rows)
    ev = evaluate_controls(prep, inputs, np.array(durations))
    assert ev.cost == pytest.approx(summary["cost"], rel=1e-9)
    csv_states = np.array([[float(r[cols[s]]) for s in states] for r in rows])
    model_states = np.vstack(ev.states)[:, :len(states)]
    np.testing.assert_allclose(csv_states, model_states, rtol=1e-9,
                               atol=1e-9 * np.abs(model_states).max())
