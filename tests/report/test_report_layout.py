"""The figures' layout: every text inside the figure, nothing over an axes."""

from __future__ import annotations

import numpy as np
import pytest

from tests.report.report_fixtures import make_result
from mpdopt_cli.report import figures

LONG = "a_very_long_state_name_with_many_parts_" * 3


@pytest.fixture
def drawn(monkeypatch):
    """The figures that save_figure wrote, kept for inspection."""
    kept = []
    save = figures.save_figure

    def keep(fig, path):
        kept.append(fig)
        return save(fig, path)

    monkeypatch.setattr(figures, "save_figure", keep)
    return kept


def _texts(fig):
    """(what, window extent) of every text drawn: titles, labels, the tick
    labels of the ticks drawn (each axis's tight box), legends, phase names."""
    renderer = fig.canvas.get_renderer()
    texts = [fig._suptitle, *fig.texts]
    boxes = [("legend", legend.get_window_extent(renderer)) for legend in fig.legends]
    for ax in fig.axes:
        texts += [ax.title, ax._left_title, ax._right_title, *ax.texts]
        if ax.axison:
            for axis in (ax.xaxis, ax.yaxis):
                box = axis.get_tightbbox(renderer)
                if box is not None:
                    boxes.append((f"{axis.axis_name} axis", box))
    for text in texts:
        if text is not None and text.get_visible() and text.get_text():
            boxes.append((text.get_text(), text.get_window_extent(renderer)))
    return boxes


def _check(fig):
    renderer = fig.canvas.get_renderer()
    frame = fig.bbox
    for text, box in _texts(fig):
        assert frame.x0 - 1 <= box.x0 and box.x1 <= frame.x1 + 1, text
        assert frame.y0 - 1 <= box.y0 and box.y1 <= frame.y1 + 1, text
    axes = [ax for ax in fig.axes if ax.axison]
    for ax in axes:
        own = [ax.yaxis.get_tightbbox(renderer), ax.xaxis.get_tightbbox(renderer)]
        for other in axes:
            if other is ax:
                continue
            assert not ax.bbox.overlaps(other.bbox)
            for box in own:
                if box is not None:
                    # an axis's labels stay off its neighbours
                    inter = box.intersection(box, other.bbox)
                    assert inter is None or inter.width < 1 or inter.height < 1
    # The axes fill the figure: margins are what the text needs, not more.
    left = min(ax.bbox.x0 for ax in axes)
    assert frame.x1 - max(ax.bbox.x1 for ax in axes) < 0.5 * fig.dpi
    return left


@pytest.mark.parametrize("big", [False, True])
def test_states_text_fits_and_margins_follow_the_labels(tmp_path, drawn, big):
    res = make_result()
    figures.draw_states([(None, res)], tmp_path / "a.png")
    short_left = _check(drawn[-1])
    x = res.x * (1e7 if big else 1.0) + (1234.5 if big else 0.0)
    long = make_result(state_names=[LONG, "x2"], x=x)
    figures.draw_states([(None, long)], tmp_path / "b.png")
    long_left = _check(drawn[-1])
    # A five-line label needs more room on the left than "x1".
    assert long_left > short_left + 40


def test_comparison_legend_and_constraint_titles_fit(tmp_path, drawn):
    a, b = make_result(), make_result(smoothing=True, problem="other")
    figures.draw_figures([("first run", a), ("second run", b)], tmp_path)
    assert len(drawn) == 3
    for fig in drawn:
        _check(fig)
        legend = fig.legends[0].get_window_extent(fig.canvas.get_renderer())
        assert legend.y1 < min(ax.bbox.y0 for ax in fig.axes)  # under the axes


def test_phase_names_sit_above_the_top_axes_under_the_title(tmp_path, drawn):
    res = make_result()
    res.phases[0].name = "first phase with a name too long to fit its span"
    figures.draw_controls([(None, res)], tmp_path / "c.png")
    fig = drawn[-1]
    _check(fig)
    renderer = fig.canvas.get_renderer()
    top = fig.axes[0]
    names = [t for t in top.texts if t.get_text()]
    assert [t.get_text() for t in names][-1] == "swing"
    title = fig._suptitle.get_window_extent(renderer)
    for t in names:
        box = t.get_window_extent(renderer)
        assert box.y0 >= top.bbox.y1 and box.y1 <= title.y0 + 1
    # Data still inside the limits: the step line's values are all visible.
    lo, hi = top.get_ylim()
    u = np.asarray(res.u)[:, 0]
    assert lo <= u.min() and u.max() <= hi


def test_many_phase_names_stay_in_the_figure_and_apart(tmp_path, drawn):
    from mpdopt_cli.result import PhaseResult

    res = make_result()
    res.phases = [PhaseResult(f"phase number {i} with a long name", i * 0.25,
                              (i + 1) * 0.25, 1) for i in range(12)]
    figures.draw_states([(None, res)], tmp_path / "s.png")
    fig = drawn[-1]
    _check(fig)  # every name inside the figure
    renderer = fig.canvas.get_renderer()
    boxes = [t.get_window_extent(renderer) for t in fig.axes[0].texts if t.get_text()]
    assert len(boxes) == 12
    # Names sharing a row do not overlap; at most the fourth row is full.
    rows = {}
    for box in boxes:
        rows.setdefault(round(box.y0), []).append(box)
    for row, members in sorted(rows.items())[:3]:
        members.sort(key=lambda b: b.x0)
        assert all(a.x1 <= b.x0 for a, b in zip(members, members[1:])), row
