"""The report's figures: ``cost.png``, ``states.png``, ``controls.png`` and,
for a problem with hard constraints, ``constraints.png``.

Every figure is a :class:`matplotlib.figure.Figure` drawn on its own
:class:`~matplotlib.backends.backend_agg.FigureCanvasAgg`: pyplot is never
imported, so drawing is safe from several threads, leaves no open figure
behind and does not change the backend of a program that uses mpdopt.

Each drawing function takes a list of *runs* ``(label, result)``; one run
draws a folder's own figures, several overlay them for a comparison (one
colour per run, the label in the legend).

Names come from problem files and are drawn as they are written: never as
mathtext (a ``$`` in a phase name is a dollar sign, and ``$\\frac{$`` cannot
make a figure fail), shortened when very long.  Non-finite or huge times
(a duration of 1e308) give a figure with what can be drawn, not an error.
"""

from __future__ import annotations

import math
import os
import uuid
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.transforms import blended_transform_factory, offset_copy

from mpdopt_cli.report.csv import has_constraints
from mpdopt_cli.result import Result

Run = tuple[str | None, Result]

DPI = 120
WIDTH_IN = 8.0
AXIS_HEIGHT_IN = 2.2
#: Room for the title (and a legend) above the stacked axes, inches.
HEAD_IN = 0.7
TIME_LABEL = "t [s]"
BOUNDARY_STYLE = {"color": "0.45", "linestyle": "--", "linewidth": 0.9}
#: A switch that a guard triggered (section 7): dotted, darker, in the legend as "guard".
GUARD_STYLE = {"color": "0.2", "linestyle": ":", "linewidth": 1.3}
FIGURE_NAMES = ("cost.png", "states.png", "controls.png")
CONSTRAINTS_FIGURE = "constraints.png"
#: Bounds (states.png and constraints.png): red dashed lines.
BOUND_STYLE = {"color": "C3", "linestyle": "--", "linewidth": 1.1}
#: Most panels of constraints.png; the rest are named in the figure, not drawn.
MAX_CONSTRAINT_PANELS = 12
#: Characters of a name drawn in a figure; a longer one is cut with "...".
MAX_LABEL = 40


def plain_label(text: str | None, width: int = MAX_LABEL) -> str | None:
    """A name from a file as matplotlib must draw it: no mathtext, bounded length.

    Used where the text goes through a legend or another path that parses
    mathtext; text drawn directly is drawn with ``parse_math=False``.
    """
    if text is None:
        return None
    text = str(text)
    if len(text) > width:
        text = text[:width - 3] + "..."
    return text.replace("$", r"\$")


def _short(text: str, width: int = MAX_LABEL) -> str:
    text = str(text)
    return text if len(text) <= width else text[:width - 3] + "..."


#: Room between the figure's edge, or two stacked axes, and what they hold,
#: inches (constrained layout's default pad).
PAD_IN = 4 / 72
#: The first guess of the margins, inches: left, right, top (less HEAD_IN),
#: bottom and the gap between axes; :func:`fit_layout` replaces them with
#: what the figure's text needs.
_GUESS_IN = (0.85, 0.25, 0.0, 0.5, 0.25)


def new_figure(n_axes: int, *, sharex: bool = True) -> tuple[Figure, list[Axes]]:
    """A report figure of ``n_axes`` stacked axes, 8 in wide, 2.2 in per axis.

    The axes are placed by :func:`fit_layout` when the figure is saved
    (:func:`save_figure`), from the measured size of the titles, labels and
    tick labels around them; until then they have a typical layout, so
    text placed in data coordinates lands nearly where it will be drawn.
    """
    n_axes = max(1, n_axes)
    fig = Figure(figsize=(WIDTH_IN, HEAD_IN + AXIS_HEIGHT_IN * n_axes), dpi=DPI)
    FigureCanvasAgg(fig)
    axes = list(fig.subplots(n_axes, 1, sharex=sharex, squeeze=False)[:, 0])
    for ax in axes:
        ax.grid(True, which="major", alpha=0.4)
    left, right, top, bottom, gap = _GUESS_IN
    _place(fig, left, right, HEAD_IN + top, bottom, gap)
    fig._mpdopt_stack = (axes, sharex)
    return fig, axes


def _place(fig: Figure, left: float, right: float, top: float, bottom: float,
           gap: float) -> None:
    """Margins and the gap between stacked axes, inches, as figure fractions."""
    width, height = fig.get_size_inches()
    rows = len(fig.axes) or 1
    # Keep a sliver of axes whatever the text needs (a huge label must not
    # make the fractions cross and the figure fail).
    left = min(left, 0.45 * width)
    right = min(right, 0.2 * width)
    room = height - top - bottom
    if room < 0.3 * height:
        scale = 0.7 * height / max(top + bottom, 1e-9)
        top, bottom, room = top * scale, bottom * scale, 0.3 * height
    axis = max((room - (rows - 1) * gap) / rows, 0.1 * room / rows)
    gap = (room - rows * axis) / max(rows - 1, 1)
    fig.subplots_adjust(left=left / width, right=1.0 - right / width,
                        top=1.0 - top / height, bottom=bottom / height,
                        hspace=gap / axis)


def _shown(artist, renderer) -> Any:
    """The window extent of a drawn text or legend, or None."""
    if artist is None or not artist.get_visible():
        return None
    if hasattr(artist, "get_text") and not artist.get_text():
        return None
    box = artist.get_window_extent(renderer)
    return box if np.all(np.isfinite(box.extents)) else None


def _margins(fig: Figure, axes: Sequence[Axes], sharex: bool, renderer) -> tuple:
    """What each axes needs around it for its own text, pixels.

    Returns (left, right, above, below): the largest needs left and right,
    and per axes the height needed above it (title, offset text, phase
    names) and below it (tick labels, x label).
    """
    left = right = 0.0
    above, below = [], []
    for k, ax in enumerate(axes):
        box = ax.bbox
        boxes = [_shown(ax.title, renderer), _shown(ax._left_title, renderer),
                 _shown(ax._right_title, renderer)]
        boxes += [_shown(t, renderer) for t in ax.texts if not t.get_clip_on()]
        if ax.axison:
            boxes.append(ax.yaxis.get_tightbbox(renderer))
            # Stacked axes sharing x show tick labels on the lowest only.
            if not sharex or k == len(axes) - 1:
                boxes.append(ax.xaxis.get_tightbbox(renderer))
        boxes = [b for b in boxes if b is not None]
        left = max([left] + [box.x0 - b.x0 for b in boxes])
        right = max([right] + [b.x1 - box.x1 for b in boxes])
        above.append(max([0.0] + [b.y1 - box.y1 for b in boxes]))
        below.append(max([0.0] + [box.y0 - b.y0 for b in boxes]))
    return left, right, above, below


def fit_layout(fig: Figure) -> None:
    """Place the stacked axes of a report figure from the text around them.

    One measurement of the titles, axis labels, tick labels and the texts
    above the axes (phase names), on the figure as it is; then margins that
    fit them with :data:`PAD_IN` to spare, the suptitle at the top and a
    figure legend at the bottom.  This is what constrained layout would do
    for a single column of axes, at the cost of one pass over the text
    instead of its solver's repeated passes over every artist.
    """
    axes, sharex = getattr(fig, "_mpdopt_stack", (fig.axes, False))
    if not axes:
        return
    renderer = fig.canvas.get_renderer()
    dpi = fig.dpi
    left, right, above, below = (np.asarray(v, dtype=float) / dpi
                                 for v in _margins(fig, axes, sharex, renderer))
    width, height = fig.get_size_inches()
    top = PAD_IN + float(above[0])
    title = _shown(fig._suptitle, renderer)
    if title is not None:
        fig._suptitle.set_y(1.0 - PAD_IN / height)
        fig._suptitle.set_verticalalignment("top")
        top += title.height / dpi + PAD_IN
    bottom = PAD_IN + float(below[-1])
    for legend in fig.legends:
        box = _shown(legend, renderer)
        if box is not None:
            bottom += box.height / dpi + PAD_IN
            # "outside lower center": under the axes, at the figure's foot.
            legend.set_loc("lower center")
            legend.set_bbox_to_anchor((0.5, PAD_IN / height), transform=fig.transFigure)
    gaps = [float(below[k] + above[k + 1]) for k in range(len(axes) - 1)]
    gap = 2 * PAD_IN + max(gaps, default=0.0)
    fig._mpdopt_layout = [PAD_IN + float(left), PAD_IN + float(right), top, bottom, gap,
                          float(above[0])]
    _place(fig, *fig._mpdopt_layout[:5])


def _make_room_above(fig: Figure) -> None:
    """Lower the top of the axes for text added above the top axes after
    :func:`fit_layout` (phase names): only their height is measured."""
    axes, _ = getattr(fig, "_mpdopt_stack", (fig.axes, False))
    layout = getattr(fig, "_mpdopt_layout", None)
    if not axes or layout is None:
        return
    renderer = fig.canvas.get_renderer()
    top_of_axes = axes[0].bbox.y1
    boxes = [_shown(t, renderer) for t in axes[0].texts if not t.get_clip_on()]
    need = max([0.0] + [(b.y1 - top_of_axes) / fig.dpi for b in boxes if b is not None])
    if need > layout[5]:
        layout[2] += need - layout[5]
        layout[5] = need
        _place(fig, *layout[:5])


def save_figure(fig: Figure, path: Path) -> Path:
    """Lay ``fig`` out (:func:`fit_layout`) and write it as PNG through a
    temporary file, so ``path`` is never partial."""
    path = Path(path)
    fit_layout(fig)
    for late in getattr(fig, "_mpdopt_late", ()):
        late()  # text placed once the axes are in place (phase names)
    if getattr(fig, "_mpdopt_late", None):
        _make_room_above(fig)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        fig.savefig(tmp, format="png", dpi=DPI)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _color(j: int) -> str:
    return f"C{j % 10}"


def _dash(j: int, runs: Sequence[Run]) -> str:
    # Overlaid runs that coincide must still all be visible.
    return "-" if len(runs) == 1 else ("-", "--", "-.", ":")[j % 4]


def _no_data(ax: Axes, text: str) -> None:
    ax.set_axis_off()
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center",
            fontsize=12, bbox={"boxstyle": "round,pad=0.6", "facecolor": "0.95",
                               "edgecolor": "0.6"})


def _switch_times(result: Result) -> list[float]:
    return [float(p.t_end) for p in result.phases[:-1] if math.isfinite(float(p.t_end))]


def _guard_ends(result: Result) -> set[float]:
    """The switch times of :func:`_switch_times` that end a guarded phase."""
    spec = getattr(result, "problem_spec", None)
    phases = getattr(spec, "phases", None) or []
    out = set()
    for i, p in enumerate(result.phases[:-1]):
        if i < len(phases) and getattr(phases[i], "guard", None) is not None \
                and math.isfinite(float(p.t_end)):
            out.add(float(p.t_end))
    return out


def _same_phases(runs: Sequence[Run]) -> bool:
    first = runs[0][1].phases
    for _, res in runs[1:]:
        if [p.name for p in res.phases] != [p.name for p in first]:
            return False
        ends = np.array([[p.t_start, p.t_end] for p in res.phases], dtype=float)
        ref = np.array([[p.t_start, p.t_end] for p in first], dtype=float)
        if not np.allclose(ends, ref, rtol=1e-9, atol=1e-12):
            return False
    return True


def _phase_names(fig: Figure, ax: Axes, result: Result) -> None:
    """Write each phase's name above ``ax``, centred in its span.

    A name that would overlap its left neighbour goes one row higher, so
    short phases stay readable; one that would leave the figure (the first
    or last phase, short) is moved inwards.  Called once the axes are in
    place (:func:`save_figure`).
    """
    if len(result.phases) < 2:
        return
    trans = blended_transform_factory(ax.transData, ax.transAxes)
    renderer = fig.canvas.get_renderer()
    edge = PAD_IN * fig.dpi
    placed: list[list] = []  # per row: the window extents already used
    for phase in result.phases:
        # Halves first: the sum of two huge times would overflow.
        mid = 0.5 * float(phase.t_start) + 0.5 * float(phase.t_end)
        if not math.isfinite(mid):
            continue
        for row in range(4):
            text = ax.text(mid, 1.02 + 0.11 * row, _short(phase.name), transform=trans,
                           ha="center", va="bottom", fontsize=8.5, color="0.25",
                           clip_on=False, parse_math=False)
            box = text.get_window_extent(renderer)
            shift = min(0.0, fig.bbox.x1 - edge - box.x1)
            shift = max(shift, edge - box.x0)
            if shift:
                text.set_transform(offset_copy(trans, fig=fig, x=shift, units="dots"))
                box = text.get_window_extent(renderer)
            box = box.expanded(1.08, 1.0)
            while len(placed) <= row:
                placed.append([])
            if row == 3 or not any(box.overlaps(b) for b in placed[row]):
                placed[row].append(box)
                break
            text.remove()


def _mark_phases(fig: Figure, axes: Sequence[Axes], runs: Sequence[Run]) -> None:
    """Dashed lines at every interior switch time; phase names on the top axis."""
    if _same_phases(runs):
        guards = _guard_ends(runs[0][1])
        for k, ax in enumerate(axes):
            for ts in _switch_times(runs[0][1]):
                if ts in guards:
                    ax.axvline(ts, **GUARD_STYLE, label="guard" if k == 0 else None)
                else:
                    ax.axvline(ts, **BOUNDARY_STYLE)
        if guards and len(runs) == 1:  # several runs: the figure's legend has the entry
            axes[0].legend(loc="best", fontsize=8, framealpha=0.8)
        # Names go on the first axis after its limits are final (they are
        # placed in data coordinates).
        axes[0].set_xlim(*_time_range(runs))
        result = runs[0][1]
        # Drawn once the axes are in place: a name's extent decides its row.
        fig._mpdopt_late = [lambda: _phase_names(fig, axes[0], result)]
        return
    labelled = False
    for j, (_, res) in enumerate(runs):
        guards = _guard_ends(res)
        for ax in axes:
            for ts in _switch_times(res):
                guard = ts in guards
                ax.axvline(ts, color=_color(j), linestyle=":" if guard else "--",
                           linewidth=0.8, alpha=0.6,
                           label="guard" if guard and not labelled else None)
                labelled = labelled or guard


def _time_range(runs: Sequence[Run]) -> tuple[float, float]:
    lo = min(float(np.min(r.t)) if len(r.t) else 0.0 for _, r in runs)
    hi = max(float(np.max(r.t)) if len(r.t) else 1.0 for _, r in runs)
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return (lo, lo + 1.0) if math.isfinite(lo) else (0.0, 1.0)
    return lo, hi


def _legend(fig: Figure, runs: Sequence[Run]) -> None:
    if len(runs) > 1:
        # Below the axes: above them it would meet the title and phase names.
        fig.legend(loc="outside lower center", ncols=min(len(runs), 3), fontsize=9,
                   frameon=False)


def _title(runs: Sequence[Run], what: str) -> str:
    if len(runs) == 1:
        return f"{plain_label(runs[0][1].problem)}: {what}"
    return f"comparison: {what}"


def draw_cost(runs: Sequence[Run], path: Path) -> Path:
    """Cost J against iteration on a log axis (symlog when some J <= 0).

    Parameters
    ----------
    runs : sequence of (label or None, Result)
        One run, or several to overlay.
    path : Path
        The PNG to write.
    """
    fig, (ax,) = new_figure(1)
    fig.set_size_inches(WIDTH_IN, HEAD_IN + 1.5 * AXIS_HEIGHT_IN)
    finite_all: list[np.ndarray] = []
    for j, (label, res) in enumerate(runs):
        cost = np.asarray(res.cost_history, dtype=float)
        it = np.arange(cost.size)
        ok = np.isfinite(cost)
        finite_all.append(cost[ok])
        name = plain_label(label) if label is not None else "J"
        if len(runs) > 1:
            name = f"{name} (J = {res.cost:.6g})"
        marker = "o" if cost.size <= 40 else None
        ax.plot(it[ok], cost[ok], color=_color(j), linestyle=_dash(j, runs),
                marker=marker, markersize=3, linewidth=1.4, label=name)
    values = np.concatenate(finite_all) if finite_all else np.zeros(0)
    if values.size == 0:
        _no_data(ax, "no cost history")
    elif np.all(values > 0):
        ax.set_yscale("log")
        _minor_marks(ax)
    else:
        # Linear within a decade of the smallest |J| that is not 0 (at most
        # eight decades below the largest), logarithmic beyond.
        nonzero = np.abs(values[values != 0])
        small = float(nonzero.min()) if nonzero.size else 1.0
        small = max(small, float(np.abs(values).max()) * 1e-8, 1e-300)
        ax.set_yscale("symlog", linthresh=10.0 ** math.floor(math.log10(small)))
    ax.set_xlabel("iteration")
    ax.set_ylabel("J")
    # Integer iterations only: no "0.5" ticks on a short run.
    ax.xaxis.get_major_locator().set_params(integer=True)
    if len(runs) == 1:
        res = runs[0][1]
        state = "converged" if res.success else "not converged"
        fig.suptitle(f"{_short(res.problem)}: final J = {res.cost:.6g}  "
                     f"({state}, {res.nit} iterations)", parse_math=False)
    else:
        fig.suptitle(_title(runs, "cost"))
    _legend(fig, runs)
    return save_figure(fig, path)


def _minor_marks(ax: Axes) -> None:
    """The minor ticks of a log y axis over several decades as one artist.

    They carry no labels there, only marks, and matplotlib makes a tick
    object for each (dozens on a long cost history, most of the time of
    cost.png); one line of tick-shaped markers at the same places draws the
    same marks.  The limits are fixed first, as the marks are placed for them.
    """
    import matplotlib
    from matplotlib.lines import Line2D
    from matplotlib.markers import TICKLEFT
    from matplotlib.ticker import NullLocator

    lo, hi = ax.get_ylim()
    if not (0 < lo < hi and math.isfinite(hi)) or math.log10(hi / lo) <= 1.5:
        return  # within a decade or so the minor ticks are labelled: keep them
    ax.set_ylim(lo, hi)
    axis = ax.yaxis
    minor = np.asarray(axis.get_minor_locator().tick_values(lo, hi), dtype=float)
    major = np.asarray(axis.get_major_locator().tick_values(lo, hi), dtype=float)
    minor = minor[(minor >= lo) & (minor <= hi)]
    if major.size:
        # As matplotlib does: no minor tick where a major one is.
        tol = 1e-5 * math.log10(hi / lo)
        near = np.abs(np.log10(minor)[:, None] - np.log10(major)[None, :]).min(axis=1)
        minor = minor[near > tol]
    axis.set_minor_locator(NullLocator())
    if not minor.size:
        return
    rc = matplotlib.rcParams
    ax.add_line(Line2D(np.zeros(minor.size), minor, linestyle="none", marker=TICKLEFT,
                       markersize=rc["ytick.minor.size"],
                       markeredgewidth=rc["ytick.minor.width"], color=rc["ytick.color"],
                       transform=blended_transform_factory(ax.transAxes, ax.transData),
                       clip_on=False, zorder=2.01))


def axis_label(name: str, width: int = 18) -> str:
    """``name`` broken at underscores into lines of about ``width`` characters,
    so a long state name stays within its own axis (no mathtext)."""
    name = plain_label(name, 3 * MAX_LABEL)
    lines: list[str] = []
    for part in name.split("_"):
        if lines and len(lines[-1]) + 1 + len(part) <= width:
            lines[-1] += "_" + part
        else:
            lines.append(part if not lines else "_" + part)
    return "\n".join(lines)


def _names(runs: Sequence[Run], attr: str) -> list[str]:
    names: list[str] = []
    for _, res in runs:
        for name in getattr(res, attr):
            if name not in names:
                names.append(name)
    return names


def draw_states(runs: Sequence[Run], path: Path) -> Path:
    """One axis per state, stacked over a shared time axis.

    Parameters
    ----------
    runs : sequence of (label or None, Result)
        One run, or several to overlay (states matched by name).
    path : Path
        The PNG to write.
    """
    names = _names(runs, "state_names")
    fig, axes = new_figure(len(names))
    if not names:
        _no_data(axes[0], "no states")
    else:
        for j, (label, res) in enumerate(runs):
            x = np.asarray(res.x, dtype=float).reshape(len(res.t), -1)
            line = {"color": _color(j), "linestyle": _dash(j, runs), "linewidth": 1.4}
            for i, name in enumerate(res.state_names):
                axes[names.index(name)].plot(res.t, x[:, i], **line,
                                             label=plain_label(label) if i == 0 else None)
        _state_bounds(runs, names, axes)
        for ax, name in zip(axes, names):
            ax.set_ylabel(axis_label(name))
        axes[-1].set_xlabel(TIME_LABEL)
        axes[0].set_xlim(*_time_range(runs))
        _mark_phases(fig, axes, runs)
    fig.suptitle(_title(runs, "states"))
    _legend(fig, runs)
    return save_figure(fig, path)


def draw_controls(runs: Sequence[Run], path: Path) -> Path:
    """One axis per control, plus one per control rate when smoothing is on.

    Controls are held constant on each step, so without smoothing they are
    drawn as steps (``steps-post``: the value on a row holds until the next
    row); with smoothing a control is a state and drawn as a line, and its
    rate v is the piecewise-constant quantity.

    Parameters
    ----------
    runs : sequence of (label or None, Result)
        One run, or several to overlay (controls matched by name).
    path : Path
        The PNG to write.
    """
    names = _names(runs, "control_names")
    rates = [n for n in names if any(r.v is not None and n in r.control_names
                                     for _, r in runs)]
    fig, axes = new_figure(len(names) + len(rates))
    if not names:
        _no_data(axes[0], "no controls")
    else:
        for j, (label, res) in enumerate(runs):
            k = len(res.t)
            u = np.asarray(res.u, dtype=float).reshape(k, -1)
            style = "default" if res.v is not None else "steps-post"
            line = {"color": _color(j), "linestyle": _dash(j, runs), "linewidth": 1.4}
            for i, name in enumerate(res.control_names):
                axes[names.index(name)].plot(res.t, u[:, i], **line, drawstyle=style,
                                             label=plain_label(label) if i == 0 else None)
            if res.v is not None:
                v = np.asarray(res.v, dtype=float).reshape(k, -1)
                for i, name in enumerate(res.control_names):
                    axes[len(names) + rates.index(name)].plot(
                        res.t, v[:, i], **line, drawstyle="steps-post")
        for ax, name in zip(axes, names):
            ax.set_ylabel(axis_label(name))
        for ax, name in zip(axes[len(names):], rates):
            ax.set_ylabel(axis_label(f"{name}_rate") + " [per s]")
        axes[-1].set_xlabel(TIME_LABEL)
        axes[0].set_xlim(*_time_range(runs))
        _mark_phases(fig, axes, runs)
    fig.suptitle(_title(runs, "controls"))
    _legend(fig, runs)
    return save_figure(fig, path)


def _finite_values(values) -> np.ndarray:
    a = np.asarray(values, dtype=float).reshape(-1)
    return a[np.isfinite(a)]


def _on_scale(bound: float, values: np.ndarray) -> bool:
    """Whether a finite ``bound`` is near enough to ``values`` to be drawn.

    A bound far from everything drawn (an inactive ``x >= -1000`` beside an
    x of order 1) would squash the curve into a flat line; it is named in
    the axis instead.  Near means within twice the values' spread (or, for
    values that hardly vary, 50 % of their magnitude) of their range.
    """
    if not math.isfinite(bound):
        return False
    if values.size == 0:
        return True
    lo, hi = float(values.min()), float(values.max())
    reach = 2.0 * max(hi - lo, 0.5 * max(abs(lo), abs(hi)), 1e-12)
    return lo - reach <= bound <= hi + reach


def _state_bounds(runs: Sequence[Run], names: list[str], axes: Sequence[Axes]) -> None:
    """Draw every run's finite state bounds on its state's axis (dashed)."""
    drawn: set[tuple[str, float]] = set()
    for _, res in runs:
        bounds = getattr(res, "constraint_state_bounds", None) or {}
        for name, pair in bounds.items():
            if name not in names:
                continue
            ax = axes[names.index(name)]
            i = res.state_names.index(name) if name in res.state_names else None
            values = (np.zeros(0) if i is None else
                      _finite_values(np.asarray(res.x, dtype=float).reshape(len(res.t), -1)[:, i]))
            for bound in pair:
                bound = float(bound)
                if (name, bound) in drawn or not math.isfinite(bound):
                    continue
                drawn.add((name, bound))
                if _on_scale(bound, values):
                    ax.axhline(bound, **BOUND_STYLE)
                else:
                    _off_scale_note(ax, f"bound {bound:.6g} off scale")


def _off_scale_note(ax: Axes, text: str) -> None:
    old = getattr(ax, "_mpdopt_note", None)
    text = text if old is None else f"{old.get_text()}; {text}"
    if old is not None:
        old.remove()
    ax._mpdopt_note = ax.text(0.995, 0.03, text, transform=ax.transAxes, ha="right",
                              va="bottom", fontsize=7.5, color="C3", parse_math=False)


def active_mask(entry: dict) -> np.ndarray:
    """The nodes of one constraint counted in its ``active_nodes``.

    An equality (kind ``point`` or ``guard``) is active at every node.  An
    inequality is active where g is within ``constraint_tol`` of a finite
    bound; the tolerance is not part of a results folder, so these are the
    ``active_nodes`` nodes nearest a finite bound, the same nodes the count
    was made of (the nearest ones are exactly those within any distance).
    """
    g = np.asarray(entry.get("g", ()), dtype=float)
    nodes = g.shape[0] if g.ndim else 0
    if entry.get("kind") in ("point", "guard"):
        return np.ones(nodes, dtype=bool)
    count = int(entry.get("active_nodes") or 0)
    mask = np.zeros(nodes, dtype=bool)
    bounds = [float(b) for b in (entry.get("lower", -math.inf), entry.get("upper", math.inf))
              if b is not None and math.isfinite(float(b))]
    if count <= 0 or not bounds or nodes == 0:
        return mask
    gap = np.min([np.abs(g.reshape(nodes, -1) - b).max(axis=1) for b in bounds], axis=0)
    gap = np.where(np.isfinite(gap), gap, np.inf)
    mask[np.argsort(gap, kind="stable")[:min(count, nodes)]] = True
    return mask


def _panels(runs: Sequence[Run]) -> list[str]:
    """Constraint names in order of first appearance (one panel each: a
    constraint defined in several phases, such as a state bound, is drawn
    across all of them in one panel)."""
    names: list[str] = []
    for _, res in runs:
        for entry in getattr(res, "constraints", None) or []:
            if str(entry["name"]) not in names:
                names.append(str(entry["name"]))
    return names


def _panel_title(entries: list[dict]) -> str:
    first = entries[0]
    worst = max((float(e.get("max_violation") or 0.0) for e in entries), default=0.0)
    mult = max((float(e.get("multiplier_max") or 0.0) for e in entries), default=0.0)
    active = sum(int(e.get("active_nodes") or 0) for e in entries)
    return (f"{_short(first['name'], 60)}  ({first.get('kind', '?')}):  largest violation "
            f"{worst:.2e}, {active} active node{'' if active == 1 else 's'}, "
            f"|multiplier| <= {mult:.3g}")


def _draw_constraint(ax: Axes, entries: list[dict], j: int, runs: Sequence[Run],
                     label: str | None, mark_worst: bool = False) -> None:
    """One run's pieces of one constraint: g(t), its bounds, its active nodes
    and, with ``mark_worst`` (a solve that did not converge), the node of its
    largest violation.

    ``label`` None draws without legend entries (they are made once, on the
    first panel)."""
    color = _color(j)
    legend = label is not None
    ring_label = "active node" if legend and j == 0 else None
    worst_label = "largest violation" if legend and j == 0 else None
    for n, entry in enumerate(entries):
        t = np.asarray(entry["t"], dtype=float).reshape(-1)
        g = np.asarray(entry["g"], dtype=float).reshape(t.size, -1)
        single = t.size == 1
        for c in range(g.shape[1]):
            ax.plot(t, g[:, c], color=color, linestyle=_dash(j, runs), linewidth=1.4,
                    marker="o" if single or t.size <= 30 else None, markersize=4,
                    clip_on=not single,  # a point at the horizon's end stays whole
                    label=plain_label(label) if n == 0 and c == 0 else None)
        mask = active_mask(entry)
        if mask.any():
            rows = np.flatnonzero(mask)
            for c in range(g.shape[1]):
                ax.plot(t[rows], g[rows, c], linestyle="none", marker="o", markersize=6,
                        markerfacecolor="none", markeredgecolor="k", markeredgewidth=0.9,
                        clip_on=False, label=ring_label)
                ring_label = None
        if mark_worst and float(entry.get("max_violation") or 0.0) > 0.0:
            # A solve that did not converge: show where it fails worst.
            at = int(np.argmin(np.abs(t - float(entry.get("t_max_violation", np.nan)))))
            ax.plot(t[[at]] * np.ones(g.shape[1]), g[at], linestyle="none", marker="X",
                    markersize=9, color="C3", clip_on=False, zorder=5,
                    label=worst_label)
            worst_label = None
        values = _finite_values(g)
        bound_label = "bound" if legend and j == 0 and n == 0 else None
        for side in ("lower", "upper"):
            bound = float(entry.get(side, math.inf if side == "upper" else -math.inf))
            if not math.isfinite(bound):
                continue
            if not _on_scale(bound, values):
                _off_scale_note(ax, f"{side} = {bound:.6g} off scale")
                continue
            if single or entry.get("lower") == entry.get("upper"):
                ax.axhline(bound, **BOUND_STYLE, label=bound_label)
            else:
                ax.hlines(bound, t.min(), t.max(), **BOUND_STYLE, label=bound_label)
            bound_label = None


def draw_constraints(runs: Sequence[Run], path: Path) -> Path:
    """``constraints.png``: each hard constraint's g(t) against its bounds.

    One panel per constraint name (at most :data:`MAX_CONSTRAINT_PANELS`;
    the figure says how many more there are, all of them are in
    ``constraints.csv``), over a shared time axis with the switch times
    marked: g at the nodes, its finite bounds as red dashed lines (for an
    equality, the target 0), the active nodes ringed and, for a solve that
    did not converge, each constraint's worst node crossed.

    Parameters
    ----------
    runs : sequence of (label or None, Result)
        One run, or several to overlay (constraints matched by name).
    path : Path
        The PNG to write.
    """
    names = _panels(runs)
    shown = names[:MAX_CONSTRAINT_PANELS]
    fig, axes = new_figure(len(shown))
    if not shown:
        _no_data(axes[0], "no hard constraints")
    else:
        for j, (label, res) in enumerate(runs):
            entries = getattr(res, "constraints", None) or []
            for p, (ax, name) in enumerate(zip(axes, shown)):
                own = [e for e in entries if str(e["name"]) == name and "g" in e]
                if own:
                    text = "g" if len(runs) == 1 else (label or f"run {j + 1}")
                    _draw_constraint(ax, own, j, runs, text if p == 0 else None,
                                     mark_worst=not res.success)
        for ax, name in zip(axes, shown):
            own = [e for _, r in runs[:1] for e in getattr(r, "constraints", None) or []
                   if str(e["name"]) == name]
            if own:
                # The top panel's title clears the phase names above it.
                pad = 18.0 if ax is axes[0] and len(runs[0][1].phases) > 1 else 4.0
                ax.set_title(_panel_title(own), fontsize=9, loc="left", pad=pad,
                             parse_math=False)
            ax.set_ylabel("g")
        axes[-1].set_xlabel(TIME_LABEL)
        axes[0].set_xlim(*_time_range(runs))
        _mark_phases(fig, axes, runs)
        if len(runs) == 1:
            axes[0].legend(loc="best", fontsize=8, framealpha=0.8)
    title = _title(runs, "hard constraints")
    if len(names) > len(shown):
        title += (f"\n({len(names) - len(shown)} more constraints not drawn; "
                  f"all are in constraints.csv)")
    fig.suptitle(title)
    _legend(fig, runs)
    return save_figure(fig, path)


def figure_names(runs: Sequence[Run]) -> list[str]:
    """The figures :func:`draw_figures` writes for ``runs``, in order."""
    names = list(FIGURE_NAMES)
    if any(has_constraints(res) for _, res in runs):
        names.append(CONSTRAINTS_FIGURE)
    return names


def draw_figures(runs: Sequence[Run], folder: Path,
                 names: Sequence[str] | None = None) -> list[Path]:
    """Write ``cost.png``, ``states.png``, ``controls.png`` and, when a run
    has hard constraints, ``constraints.png`` into ``folder``.

    Parameters
    ----------
    runs : sequence of (label or None, Result)
        One run, or several to overlay.
    folder : Path
        Where the PNG files go.
    names : sequence of str, optional
        Only these of :func:`figure_names` (default: all of them).
    """
    folder = Path(folder)
    drawers = {"cost.png": draw_cost, "states.png": draw_states,
               "controls.png": draw_controls, CONSTRAINTS_FIGURE: draw_constraints}
    wanted = figure_names(runs)
    if names is not None:
        wanted = [n for n in wanted if n in names]
    return [drawers[name](runs, folder / name) for name in wanted]
