"""What a user sees of hard constraints: summary.json, constraints.csv,
constraints.png, the state bounds in states.png and the end-of-solve table.

The results are built by hand (no solve); the example problems that use
hard constraints are loaded once the constraint core exists.
"""

from __future__ import annotations

import importlib.util
import io
import json
import math
import types
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from rich.console import Console

from tests.report.report_fixtures import make_result
from mpdopt_cli.console import summary_table
from mpdopt_cli.errors import ProblemError
from mpdopt_cli.report import plot_folders, read_results, write_results
from mpdopt_cli.report.csv import CONSTRAINTS_NAME
from mpdopt_cli.report.figures import MAX_CONSTRAINT_PANELS, active_mask, draw_constraints
from mpdopt_cli.report.summary import CONSTRAINT_KEYS, summary_dict

ROOT = Path(__file__).resolve().parents[2]
BOUND = 1.2  # the upper bound on x1


def _phase_rows(res, i):
    return np.flatnonzero(res.phase_index == i)


def constrained_result(**changes):
    """make_result's two phases with three hard constraints on them.

    x1 is held at its upper bound 1.2 where sin(t) + 1/3 would exceed it
    (nodes t = 1.4 and 1.8 of phase "swing"; none in "lift", whose x1 stays
    below), a path constraint x2 + tau >= -4 in "lift" that
    is violated by 0.05 at its last node, and an exact point constraint at
    the end of "swing" with two components.
    """
    res = make_result(**changes)
    x = res.x.copy()
    x[:, 0] = np.minimum(np.sin(res.t) + 1.0 / 3.0, BOUND)
    res.x = x
    entries = []
    for i, phase in enumerate(res.phases):
        rows = _phase_rows(res, i)
        g = x[rows, 0]
        mult = np.where(g >= BOUND, 0.5 + rows / 10.0, 0.0)
        gap = np.abs(g - BOUND)
        entries.append({
            "name": "state_bounds.x1", "kind": "state_bound", "phase": phase.name,
            "max_violation": 0.0, "t_max_violation": float(res.t[rows][np.argmin(gap)]),
            "active_nodes": int(np.sum(gap <= 1e-6)), "multiplier_max": float(mult.max()),
            "t": res.t[rows].copy(), "g": g.copy(), "lower": -math.inf, "upper": BOUND,
            "multiplier": mult, "state": "x1"})
    rows = _phase_rows(res, 0)
    g = x[rows, 1] + res.u[rows, 0]
    g[-1] = -4.05
    entries.append({
        "name": "lift.path1", "kind": "path", "phase": "lift", "max_violation": 0.05,
        "t_max_violation": 1.0, "active_nodes": 0, "multiplier_max": 7.25,
        "t": res.t[rows].copy(), "g": g, "lower": -4.0, "upper": math.inf,
        "multiplier": np.array([0.0, 0.0, 0.0, 0.0, -7.25]), "state": None})
    entries.append({
        "name": "swing.point", "kind": "point", "phase": "swing", "max_violation": 3e-9,
        "t_max_violation": 3.0, "active_nodes": 1, "multiplier_max": 41.5,
        "t": np.array([3.0]), "g": np.array([[1e-9, -3e-9]]), "lower": 0.0, "upper": 0.0,
        "multiplier": np.array([[41.5, -2.0]]), "state": None})
    res.constraints = entries
    res.constraint_violation = 0.05
    res.constraint_state_bounds = {"x1": (-math.inf, BOUND)}
    res.penalty_capped = False
    res.outer_iterations = 4
    return res


def _pixel_std(path):
    with Image.open(path) as img:
        return float(np.asarray(img.convert("L"), dtype=float).std())


def test_summary_has_exactly_the_contract_keys_per_constraint(tmp_path):
    res = constrained_result()
    folder = write_results(res, tmp_path / "out", figures=False)
    data = json.loads((folder / "summary.json").read_text())
    assert data["constraint_violation"] == 0.05
    assert data["outer_iterations"] == 4 and data["penalty_capped"] is False
    assert [list(c) for c in data["constraints"]] == [list(CONSTRAINT_KEYS)] * 4
    assert data["constraints"][0] == {
        "name": "state_bounds.x1", "kind": "state_bound", "phase": "lift",
        "max_violation": 0.0, "t_max_violation": 1.0, "active_nodes": 0,
        "multiplier_max": 0.0}
    swing = data["constraints"][1]
    assert (swing["phase"], swing["active_nodes"]) == ("swing", 2)
    assert swing["multiplier_max"] == pytest.approx(0.5 + 7 / 10.0)  # row 7, t = 1.8
    assert data["constraints"][3] == {
        "name": "swing.point", "kind": "point", "phase": "swing", "max_violation": 3e-9,
        "t_max_violation": 3.0, "active_nodes": 1, "multiplier_max": 41.5}
    # No node arrays in the summary: they are in constraints.csv.
    assert sorted(p.name for p in folder.iterdir()) == [
        CONSTRAINTS_NAME, "summary.json", "trajectory.csv"]


def test_no_hard_constraints_no_keys_and_no_files(tmp_path):
    res = make_result()
    res.constraint_violation = None  # the core's value for "no hard constraints"
    res.constraints = None
    data = summary_dict(res)
    assert not {"constraint_violation", "constraints", "penalty_capped",
                "outer_iterations"} & set(data)
    folder = write_results(res, tmp_path / "out")
    assert not (folder / CONSTRAINTS_NAME).exists()
    assert not (folder / "constraints.png").exists()


def test_constraints_csv_round_trip_is_exact(tmp_path):
    res = constrained_result()
    folder = write_results(res, tmp_path / "out", figures=False)
    lines = (folder / CONSTRAINTS_NAME).read_text().splitlines()
    head = lines[0].split(",")
    assert head[:6] == ["t", "phase", "state_bounds.x1", "state_bounds.x1.lower",
                        "state_bounds.x1.upper", "state_bounds.x1.multiplier"]
    assert "swing.point[2].multiplier" in head
    assert len(lines) == 1 + len(res.t)  # the rows of trajectory.csv
    back = read_results(folder)
    assert back.constraint_violation == 0.05 and back.outer_iterations == 4
    assert back.constraint_state_bounds == {"x1": (-math.inf, BOUND)}
    assert len(back.constraints) == len(res.constraints)
    for want, got in zip(res.constraints, back.constraints):
        for key in CONSTRAINT_KEYS + ("lower", "upper", "state"):
            assert got[key] == want[key], (want["name"], key)
        for key in ("t", "g", "multiplier"):
            assert got[key].shape == np.shape(want[key]), (want["name"], key)
            assert np.array_equal(got[key], want[key]), (want["name"], key)


def test_a_summary_listing_constraints_needs_the_csv(tmp_path):
    folder = write_results(constrained_result(), tmp_path / "out", figures=False)
    (folder / CONSTRAINTS_NAME).unlink()
    with pytest.raises(ProblemError, match="no constraints.csv"):
        read_results(folder)


def test_active_nodes_marked_are_the_counted_ones():
    res = constrained_result()
    swing = res.constraints[1]
    assert np.array_equal(active_mask(swing), swing["g"] >= BOUND)
    assert active_mask(res.constraints[2]).sum() == 0
    assert active_mask(res.constraints[3]).tolist() == [True]  # an equality


def test_constraints_figure_is_drawn_and_redrawn_by_plot(tmp_path):
    res = constrained_result()
    folder = write_results(res, tmp_path / "out")
    png = folder / "constraints.png"
    assert png.exists() and _pixel_std(png) > 20.0
    assert res.report_errors == []
    first = png.read_bytes()
    png.unlink()
    (folder / "states.png").unlink()
    written = plot_folders([folder])
    assert png in written and (folder / "states.png") in written
    # Redrawn from summary.json and constraints.csv: the same picture.
    assert png.read_bytes() == first


def test_states_figure_draws_the_state_bounds(tmp_path):
    with_bounds = write_results(constrained_result(), tmp_path / "a")
    res = constrained_result()
    res.constraint_state_bounds = {}
    without = write_results(res, tmp_path / "b")
    with Image.open(with_bounds / "states.png") as a, Image.open(without / "states.png") as b:
        a, b = np.asarray(a.convert("RGB"), dtype=int), np.asarray(b.convert("RGB"), dtype=int)
    # The dashed bound is red (C3 = #d62728): red pixels only where it is drawn.
    def red(img):
        return int(np.sum((img[..., 0] > 180) & (img[..., 1] < 90) & (img[..., 2] < 90)))
    assert red(a) > 200 and red(b) == 0


def test_many_constraints_are_capped_and_said_so(tmp_path):
    res = constrained_result()
    extra = []
    rows = _phase_rows(res, 1)
    for j in range(MAX_CONSTRAINT_PANELS + 3):
        extra.append({**res.constraints[2], "name": f"swing.path{j + 1}", "phase": "swing",
                      "t": res.t[rows], "g": np.cos(res.t[rows] + j),
                      "multiplier": np.zeros(rows.size), "lower": -0.9, "upper": 0.9})
    res.constraints = res.constraints + extra
    path = draw_constraints([(None, res)], tmp_path / "c.png")
    with Image.open(path) as img:
        height = img.size[1]
    capped = draw_constraints([(None, constrained_result())], tmp_path / "d.png")
    with Image.open(capped) as img:
        assert height > img.size[1]  # 12 panels against 3
    assert _pixel_std(path) > 20.0


def _table_text(res, width=160):
    console = Console(width=width, record=True, file=io.StringIO())
    console.print(summary_table(res, Path("results/x")))
    return console.export_text()


def test_end_table_has_one_row_per_constraint():
    res = constrained_result()
    text = _table_text(res)
    rows = [line for line in text.splitlines() if "state_bounds.x1" in line
            or "lift.path1" in line or "swing.point" in line]
    assert len(rows) == 4, text
    path = next(r for r in rows if "lift.path1" in r)
    assert "5.000e-02" in path and "lift" in path and "t = 1" in path
    assert "2 active" in next(r for r in rows if "state_bounds.x1" in r and "swing" in r)
    assert "largest violation 5.000e-02" in text


def test_end_table_is_plain_text_safe():
    res = constrained_result()
    res.constraints[2]["name"] = "evil\x1b[2J[bold]name[/bold]"
    text = _table_text(res)
    assert "\x1b" not in text and "\\x1b[2J[bold]name[/bold]" in text


def test_end_table_without_constraints_is_unchanged():
    res = make_result()
    assert "violation" not in _table_text(res)


CORE = importlib.util.find_spec("mpdopt_cli.constraints") is not None
EXAMPLES = ["bryson-denham.toml", "cartpole-track-limit.toml",
            "rover-upright-hard.toml"]


@pytest.mark.skipif(not CORE, reason="the hard-constraint keys of the problem file "
                    "(mpdopt_cli.constraints) are not built yet")
@pytest.mark.parametrize("name", EXAMPLES)
def test_constrained_examples_load(name):
    from mpdopt_cli.spec import load_problem
    problem = load_problem(ROOT / "problems" / name)
    assert problem.name == Path(name).stem


def test_end_table_names_the_tolerance_of_the_problem_solved():
    res = constrained_result()
    res.problem_spec = types.SimpleNamespace(solver=types.SimpleNamespace(constraint_tol=1e-8))
    assert "largest violation 5.000e-02 (constraint_tol 1e-08), 4 multiplier updates" \
        in _table_text(res)


def test_progress_lines_show_the_violation(capsys):
    from scipy.optimize import OptimizeResult

    from mpdopt_cli.console import Progress
    progress = Progress(enabled=True)
    progress(OptimizeResult(nit=1, fun=2.5, gradient_norm=1e-3, step=1.0,
                            violation=3.25e-4, stage="AL 2"))
    progress(OptimizeResult(nit=1, fun=2.5, gradient_norm=1e-3, step=1.0))
    first, second = capsys.readouterr().err.splitlines()
    assert "violation = 3.25e-04  (stage AL 2)" in first
    assert "violation" not in second


def test_a_name_that_ends_like_a_bound_column_reads_back(tmp_path):
    res = constrained_result()
    res.constraints[2]["name"] = "state_bounds.x1.upper"  # the first group's bound column
    back = read_results(write_results(res, tmp_path / "out", figures=False))
    got = back.constraints[2]
    assert got["name"] == "state_bounds.x1.upper" and np.array_equal(got["g"],
                                                                       res.constraints[2]["g"])
    assert back.constraints[1]["upper"] == BOUND


@pytest.mark.parametrize("spoil, match", [
    (lambda text: text.replace("state_bounds.x1.lower", "other", 1), "column 4 is 'other'"),
    (lambda text: text.replace("\n", ",extra\n", 1), "groups of 4"),
    (lambda text: text.replace("\n1.0,lift,", "\n1.0,lift,oops", 1), "state_bounds.x1"),
])
def test_a_damaged_constraints_csv_is_named(tmp_path, spoil, match):
    folder = write_results(constrained_result(), tmp_path / "out", figures=False)
    path = folder / CONSTRAINTS_NAME
    path.write_text(spoil(path.read_text()))
    with pytest.raises(ProblemError, match=match) as info:
        read_results(folder)
    assert CONSTRAINTS_NAME in str(info.value)


def _red_pixels(path):
    with Image.open(path) as img:
        a = np.asarray(img.convert("RGB"), dtype=int)
    return int(np.sum((a[..., 0] > 180) & (a[..., 1] < 90) & (a[..., 2] < 90)))


def test_a_failed_solve_crosses_each_constraints_worst_node(tmp_path):
    good = draw_constraints([(None, constrained_result())], tmp_path / "good.png")
    failed = constrained_result(success=False, status=1, message="not converged")
    bad = draw_constraints([(None, failed)], tmp_path / "bad.png")
    # Red crosses (C3) at lift.path1's t = 1 and swing.point's t = 3 and in the legend.
    assert _red_pixels(bad) > _red_pixels(good) + 150
