"""summary.json and trajectory.csv: content, precision and the round trip."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from tests.report.report_fixtures import make_result
from mpdopt_cli.errors import ProblemError
from mpdopt_cli.report import read_results, write_results

CONTRACT_KEYS = ["problem", "cost", "iterations", "converged", "message",
                 "cost_history", "gradient_norm", "wall_time_s", "timings",
                 "phases", "cost_terms"]


def _reject_constant(name):
    raise AssertionError(f"summary.json holds {name}, which is not JSON")


@pytest.mark.parametrize("smoothing", [False, True])
def test_trajectory_csv_layout_and_full_precision(tmp_path, smoothing):
    res = make_result(smoothing=smoothing)
    folder = write_results(res, tmp_path / "out", figures=False)
    with (folder / "trajectory.csv").open(newline="") as fh:
        rows = list(csv.reader(fh))
    expected = ["t", "phase", "x1", "x2", "tau"] + (["tau_rate"] if smoothing else [])
    assert rows[0] == expected
    body = rows[1:]
    assert len(body) == 5 + 6  # steps + 1 nodes per phase
    assert [r[1] for r in body] == ["lift"] * 5 + ["swing"] * 6
    # The switch time appears twice: end of "lift", start of "swing".
    assert body[4][0] == body[5][0] == "1.0"
    columns = [res.t, res.x[:, 0], res.x[:, 1], res.u[:, 0]]
    if smoothing:
        columns.append(res.v[:, 0])
    for j, column in enumerate(columns):
        cells = [r[j if j == 0 else j + 1] for r in body]
        for cell, value in zip(cells, column):
            back = float(cell)
            assert back == value and float(repr(back)) == back
            assert cell == repr(float(value))


def test_summary_has_every_contract_key_and_is_strict_json(tmp_path):
    res = make_result(gradient_norm=math.nan, cost_history=[2.0, math.inf, 1.0])
    folder = write_results(res, tmp_path / "out", figures=False)
    text = (folder / "summary.json").read_text()
    data = json.loads(text, parse_constant=_reject_constant)
    for key in CONTRACT_KEYS:
        assert key in data, key
    assert text.startswith('{\n  "')  # indent 2
    assert data["gradient_norm"] is None and data["cost_history"] == [2.0, None, 1.0]
    assert set(data["timings"]) >= {"load_s", "compile_s", "solve_s", "write_s"}
    assert data["timings"]["compile_s"] == 0.1
    assert data["timings"]["write_s"] >= 0.0
    assert data["phases"] == [
        {"name": "lift", "t_start": 0.0, "t_end": 1.0, "steps": 4,
         "running_cost": 0.01, "point_cost": 1e-4, "residual": 2e-3},
        {"name": "swing", "t_start": 1.0, "t_end": 3.0, "steps": 5,
         "running_cost": 0.02, "point_cost": 5e-5, "residual": None}]
    assert data["cost_terms"] == {"running": [0.01, 0.02], "point": [1e-4, 5e-5]}
    assert data["states"] == ["x1", "x2"] and data["controls"] == ["tau"]
    # Trajectory-independent keys only: no arrays of node values.
    assert not {"t", "x", "u", "v", "w"} & set(data)


@pytest.mark.parametrize("smoothing", [False, True])
def test_read_results_round_trip_is_exact(tmp_path, smoothing):
    res = make_result(smoothing=smoothing)
    back = read_results(write_results(res, tmp_path / "out", figures=False))
    for name in ("t", "x", "u", "phase_index"):
        assert np.array_equal(getattr(back, name), getattr(res, name)), name
    if smoothing:
        assert np.array_equal(back.v, res.v)
    else:
        assert back.v is None
    assert back.w is None
    assert back.state_names == res.state_names
    assert back.control_names == res.control_names
    assert [p.to_dict() for p in back.phases] == [p.to_dict() for p in res.phases]
    assert back.cost == res.cost and back.cost_history == res.cost_history
    assert (back.nit, back.nfev, back.success, back.status) == (6, 9, True, 0)
    assert back.parameters == {"L": 0.75} and back.smoothing is smoothing
    assert back.timings["solve_s"] == 0.12 and back.source == "swing.toml"


def test_round_trip_without_controls(tmp_path):
    res = make_result(controls=False)
    back = read_results(write_results(res, tmp_path / "out"))
    assert back.control_names == [] and back.u.shape == (11, 0)
    assert np.array_equal(back.x, res.x)


def test_non_finite_summary_numbers_read_back_as_nan(tmp_path):
    res = make_result(gradient_norm=math.nan, cost=math.inf)
    back = read_results(write_results(res, tmp_path / "out", figures=False))
    assert math.isnan(back.gradient_norm) and math.isnan(back.cost)


def _written(tmp_path):
    return write_results(make_result(), tmp_path / "out", figures=False)


@pytest.mark.parametrize("spoil, match", [
    (lambda f: None, None),
    (lambda f: (f / "summary.json").unlink(), "has no summary.json"),
    (lambda f: (f / "summary.json").write_text("{not json"), "cannot be read"),
    (lambda f: (f / "summary.json").write_text("[1, 2]"), "not a JSON object"),
    (lambda f: (f / "trajectory.csv").unlink(), "has no trajectory.csv"),
    (lambda f: (f / "trajectory.csv").write_text("t,phase,a,b\n"), "header"),
    (lambda f: (f / "trajectory.csv").write_text(
        "t,phase,x1,x2,tau\n0.0,lift,1.0,oops,2.0\n"), "line 2"),
    (lambda f: (f / "trajectory.csv").write_text(
        "t,phase,x1,x2,tau\n0.0,nowhere,1.0,1.0,2.0\n"), "phase column"),
])
def test_read_results_errors_name_the_folder(tmp_path, spoil, match):
    folder = _written(tmp_path)
    if match is None:  # the folder itself is missing
        folder = tmp_path / "missing"
        match = "not a results folder"
    else:
        spoil(folder)
    with pytest.raises(ProblemError, match=match) as info:
        read_results(folder)
    assert info.value.file == str(folder)


def test_the_second_drawing_process_only_where_a_core_is_free(monkeypatch):
    import os

    from mpdopt_cli.report import folder as folder_module

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    monkeypatch.setattr(os, "getloadavg", lambda: (0.5, 0.5, 0.5))
    assert folder_module._spare_core()
    monkeypatch.setattr(os, "getloadavg", lambda: (3.5, 3.0, 3.0))  # four busy cores
    assert not folder_module._spare_core()
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0}, raising=False)
    monkeypatch.setattr(os, "getloadavg", lambda: (0.0, 0.0, 0.0))
    assert not folder_module._spare_core()  # one core: nothing to gain
