"""The PNG figures, the folder's atomic replacement and plot_folders."""

from __future__ import annotations

import re

from pathlib import Path

import pytest
from PIL import Image

from tests.report.report_fixtures import make_result
from mpdopt_cli.report import plot_folders, read_results, write_results
from mpdopt_cli.report.figures import AXIS_HEIGHT_IN, DPI, HEAD_IN, WIDTH_IN
from mpdopt_cli.errors import ProblemError

FIGURES = ("cost.png", "states.png", "controls.png")


def _size(n_axes):
    return (round(WIDTH_IN * DPI), round((HEAD_IN + AXIS_HEIGHT_IN * n_axes) * DPI))


@pytest.mark.parametrize("smoothing, control_axes", [(False, 1), (True, 2)])
def test_figures_are_png_of_the_report_size(tmp_path, smoothing, control_axes):
    folder = write_results(make_result(smoothing=smoothing), tmp_path / "out")
    for name in FIGURES:
        assert (folder / name).stat().st_size > 5000, name
    with Image.open(folder / "states.png") as img:
        assert img.format == "PNG" and img.size == _size(2)
    with Image.open(folder / "controls.png") as img:
        assert img.size == _size(control_axes)  # + one axis for the rate with smoothing
    assert not (folder / "animation.gif").exists()  # no animation table


def test_no_controls_and_non_positive_costs_still_draw(tmp_path):
    res = make_result(controls=False, cost_history=[1.0, 0.0, -0.5], cost=-0.5)
    folder = write_results(res, tmp_path / "out")
    with Image.open(folder / "controls.png") as img:
        assert img.size == _size(1)
    assert (folder / "cost.png").stat().st_size > 5000


def test_figures_false_writes_data_only(tmp_path):
    folder = write_results(make_result(), tmp_path / "out", figures=False)
    assert sorted(p.name for p in folder.iterdir()) == ["summary.json", "trajectory.csv"]


def test_existing_results_folder_is_replaced_whole(tmp_path):
    target = write_results(make_result(), tmp_path / "out")
    assert (target / "states.png").exists()
    write_results(make_result(), target, figures=False)
    assert not (target / "states.png").exists()  # a figure of the older run is gone
    assert (target / "summary.json").exists()
    # Nothing temporary is left beside it.
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_a_folder_with_files_mpdopt_did_not_write_is_refused(tmp_path):
    target = tmp_path / "out"
    target.mkdir()
    (target / "stale.txt").write_text("the user's")
    with pytest.raises(ProblemError, match="not an mpdopt results folder"):
        write_results(make_result(), target, figures=False)
    assert [p.name for p in target.iterdir()] == ["stale.txt"]


def test_a_failed_write_keeps_the_old_folder(tmp_path):
    target = tmp_path / "out"
    write_results(make_result(), target, figures=False)
    before = (target / "summary.json").read_text()
    broken = make_result(x=make_result().x[:3])  # wrong shape: the CSV writer refuses
    with pytest.raises(ValueError, match="shape"):
        write_results(broken, target, figures=False)
    assert (target / "summary.json").read_text() == before
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_output_path_that_is_a_file_is_a_problem_error(tmp_path):
    (tmp_path / "out").write_text("")
    with pytest.raises(ProblemError, match="not a folder"):
        write_results(make_result(), tmp_path / "out")


def test_plot_folders_redraws_one_in_place_and_overlays_several(tmp_path):
    a = write_results(make_result(), tmp_path / "a", figures=False)
    b = write_results(make_result(smoothing=True, problem="other"), tmp_path / "b",
                      figures=False)
    written = plot_folders([a])
    assert sorted(p.name for p in written) == sorted(FIGURES)
    assert all((a / n).stat().st_size > 5000 for n in FIGURES)
    written = plot_folders([a, b])
    assert {p.parent for p in written} == {tmp_path / "comparison"}
    with Image.open(tmp_path / "comparison" / "controls.png") as img:
        assert img.size == _size(2)  # b's rate axis is drawn too
    custom = plot_folders([a, b], out=tmp_path / "cmp")
    assert all(p.exists() and p.parent == tmp_path / "cmp" for p in custom)
    assert read_results(a).problem == "swing-test"  # the data are untouched
    with pytest.raises(ProblemError):
        plot_folders([])


def test_no_pyplot_and_no_open_figures(tmp_path):
    # The reporters draw on Figure objects with their own Agg canvas: pyplot
    # (its global backend and figure registry) is never used.
    import mpdopt_cli.report as report
    for source in Path(report.__file__).parent.glob("*.py"):
        imports = re.findall(r"^\s*(?:from|import)\s+matplotlib.*$",
                             source.read_text(), flags=re.M)
        assert not [line for line in imports if "pyplot" in line], source.name
    import matplotlib.pyplot as plt
    write_results(make_result(smoothing=True), tmp_path / "again")
    assert plt.get_fignums() == []


@pytest.mark.parametrize("history", [
    [5e4, 3e3, 80.0, 2.0, 0.07, 0.0123],  # six decades: the minor ticks are marks only
    [2.0, 1.5, 1.2],  # within a decade: matplotlib's labelled minor ticks
])
def test_the_cost_figure_is_the_picture_matplotlibs_own_ticks_give(tmp_path, monkeypatch,
                                                                   history):
    from mpdopt_cli.report import figures

    res = make_result(cost_history=history, cost=history[-1])
    figures.draw_cost([(None, res)], tmp_path / "marks.png")
    monkeypatch.setattr(figures, "_minor_marks", lambda ax: None)
    figures.draw_cost([(None, res)], tmp_path / "ticks.png")
    with Image.open(tmp_path / "marks.png") as a, Image.open(tmp_path / "ticks.png") as b:
        assert a.size == b.size
        assert a.tobytes() == b.tobytes()
