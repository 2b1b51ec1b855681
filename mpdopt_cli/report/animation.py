"""``animation.gif``: named points and the segments between them over time.

The ``[output.animation]`` table gives each point as two expressions of the
states, the parameters and ``t``.  They are parsed with the whitelisted
parser (nothing from a file is executed), evaluated on every node, resampled
to ``fps`` frames per second of simulated time and drawn into a GIF: the
still parts (axes, grid, title, ground) once, then on each frame only the
moving artists over that picture, each frame handed to pillow as it is
drawn (matplotlib's animation writers would draw the whole figure twice a
frame).

What a GIF can cost is bounded whatever the file says: at most
:data:`MAX_FRAMES` frames (a longer animation is resampled to that many,
over the whole horizon), played at most :data:`MAX_PLAYBACK_FPS` frames per
second (the shortest delay viewers honour); only the finite part of the
time grid is drawn (a duration of 1e308 gives a horizon no frame count can
cover).
"""

from __future__ import annotations

import math
import os
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping

import numpy as np

from mpdopt_cli.errors import ProblemError
from mpdopt_cli.result import Result

if TYPE_CHECKING:
    import sympy
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

# matplotlib and PIL are imported by the drawing code only: checking the
# animation table (``plan_animation``, run by ``mpdopt check``) needs neither;
# sympy by the table's check only, so importing the reporters (which every
# command that writes a folder does) costs none of the three.

ANIMATION_NAME = "animation.gif"
ROOT = "output.animation"
FIGSIZE_IN = (5.0, 4.0)
DPI = 80
DEFAULT_FPS = 20
MARGIN = 0.10
#: Width over height of the drawing area of a frame (5 x 4 in less the title).
BOX_ASPECT = 1.3
#: The most frames a GIF gets (50 s at the default 20 fps).
MAX_FRAMES = 1000
#: GIF delays below 20 ms are not honoured by viewers (they show 100 ms).
MAX_PLAYBACK_FPS = 50


def _get(table: Any, key: str, default: Any = None) -> Any:
    """A key of the table, whether it is a dict or a pydantic model."""
    if isinstance(table, Mapping):
        return table.get(key, default)
    value = getattr(table, key, default)
    return default if value is None else value


def _parse(source: Any, names: Mapping[str, sympy.Expr], file: str | None,
           path: str) -> sympy.Expr:
    # Imported here: the reporters need the parser only for an animation.
    from mpdopt_cli.symbolic.parse import parse_expression
    if isinstance(source, bool) or not isinstance(source, (str, int, float)):
        raise ProblemError(f"expected an expression (a string or a number), got "
                           f"{type(source).__name__}", file=file, path=path)
    try:
        return parse_expression(source, names, file=file, path=path)
    except ProblemError as err:
        raise err.with_context(file=file, path=path) from err.__cause__


@dataclass
class AnimationPlan:
    """An animation table checked and turned into numeric callables.

    Attributes
    ----------
    points : dict of str to (callable, callable)
        x and y of each point as functions of (t, x) with t (K,) and
        x (K, n); each returns an array (K,).
    segments : list of (str, str)
    circles : list of (str, callable)
        The point a circle is centred on and its radius as a function of (t, x).
    xlim, ylim : (float, float) or None
    fps : int
    time_label : bool
    ground : float or None
    """

    points: dict[str, tuple[Callable, Callable]]
    segments: list[tuple[str, str]]
    circles: list[tuple[str, Callable]]
    xlim: tuple[float, float] | None
    ylim: tuple[float, float] | None
    fps: int
    time_label: bool
    ground: float | None


def _numeric(expr: sympy.Expr, args: list[sympy.Symbol],
             subs: Mapping[sympy.Symbol, float]) -> Callable:
    """``expr`` with parameters substituted, as f(t, x) -> array (K,)."""
    import sympy

    expr = expr.subs(subs)
    fn = sympy.lambdify(args, expr, modules="numpy")

    def evaluate(t: np.ndarray, x: np.ndarray) -> np.ndarray:
        with np.errstate(all="ignore"):
            out = fn(t, *x.T)
        return np.broadcast_to(np.asarray(out, dtype=float), t.shape).copy()

    return evaluate


def _limits(value: Any, file: str | None, path: str) -> tuple[float, float] | None:
    if value is None:
        return None
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError) as err:
        raise ProblemError("expected two numbers [low, high]", file=file,
                           path=path) from err
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ProblemError(f"expected finite numbers with low < high, got "
                           f"[{lo}, {hi}]", file=file, path=path)
    return lo, hi


def plan_animation(table: Any, state_names: list[str], parameters: Mapping[str, float],
                   *, file: str | None = None) -> AnimationPlan:
    """Check an animation table and compile its expressions.

    Can run before a solve, so a mistake in the table is reported before
    any time is spent optimising.

    Parameters
    ----------
    table : dict or pydantic model
        The ``[output.animation]`` table.
    state_names : list of str
        The problem's states, in order.
    parameters : mapping of str to float
        The problem's parameters, substituted as numbers.
    file : str, optional
        The problem file, named in errors.

    Raises
    ------
    ProblemError
        A key path like ``output.animation.points.wheel[0]`` and what is wrong.
    """
    import sympy

    t_sym = sympy.Symbol("t")
    states = [sympy.Symbol(s) for s in state_names]
    names: dict[str, sympy.Expr] = {s: sym for s, sym in zip(state_names, states)}
    names["t"] = t_sym
    subs = {}
    for pname, pvalue in parameters.items():
        sym = sympy.Symbol(pname)
        names.setdefault(pname, sym)
        subs[sym] = float(pvalue)
    args = [t_sym, *states]

    raw_points = _get(table, "points", {}) or {}
    if not isinstance(raw_points, Mapping) or not raw_points:
        raise ProblemError("expected at least one point: name = [x expression, "
                           "y expression]", file=file, path=f"{ROOT}.points")
    points = {}
    for name, pair in raw_points.items():
        where = f"{ROOT}.points.{name}"
        if isinstance(pair, (str, bytes)) or not hasattr(pair, "__len__") or len(pair) != 2:
            raise ProblemError("expected two expressions [x, y]", file=file, path=where)
        points[str(name)] = tuple(
            _numeric(_parse(src, names, file, f"{where}[{i}]"), args, subs)
            for i, src in enumerate(pair))

    segments = []
    for i, seg in enumerate(_get(table, "segments", []) or []):
        where = f"{ROOT}.segments[{i}]"
        if isinstance(seg, (str, bytes)) or not hasattr(seg, "__len__") or len(seg) != 2:
            raise ProblemError("expected two point names [from, to]", file=file,
                               path=where)
        for end in seg:
            if end not in points:
                raise ProblemError(f"unknown point {end!r} (points: "
                                   f"{', '.join(points)})", file=file, path=where)
        segments.append((str(seg[0]), str(seg[1])))

    circles = []
    for i, circ in enumerate(_get(table, "circles", []) or []):
        where = f"{ROOT}.circles[{i}]"
        at = _get(circ, "at")
        if at not in points:
            raise ProblemError(f"unknown point {at!r} (points: {', '.join(points)})",
                               file=file, path=f"{where}.at")
        radius = _get(circ, "radius")
        if radius is None:
            raise ProblemError("missing radius", file=file, path=f"{where}.radius")
        circles.append((str(at), _numeric(_parse(radius, names, file, f"{where}.radius"),
                                          args, subs)))

    fps = _get(table, "fps", DEFAULT_FPS)
    if isinstance(fps, bool) or not isinstance(fps, (int, np.integer)) or fps < 1:
        raise ProblemError(f"expected a whole number of frames per second >= 1, got "
                           f"{fps!r}", file=file, path=f"{ROOT}.fps")
    ground = _get(table, "ground")
    if ground is not None:
        try:
            ground = float(ground)
        except (TypeError, ValueError) as err:
            raise ProblemError("expected a number (the ground's height)", file=file,
                               path=f"{ROOT}.ground") from err
    return AnimationPlan(points=points, segments=segments, circles=circles,
                         xlim=_limits(_get(table, "xlim"), file, f"{ROOT}.xlim"),
                         ylim=_limits(_get(table, "ylim"), file, f"{ROOT}.ylim"),
                         fps=int(fps), time_label=bool(_get(table, "time_label", True)),
                         ground=ground)


def frame_times(t: np.ndarray, fps: int) -> np.ndarray:
    """Frame times, seconds: ``fps`` frames per simulated second, at least 2
    and at most :data:`MAX_FRAMES`, over the finite times of ``t``."""
    finite = t[np.isfinite(t)]
    if finite.size == 0:
        return np.zeros(2)
    t0, t1 = float(np.min(finite)), float(np.max(finite))
    with np.errstate(over="ignore"):
        frames = (t1 - t0) * float(fps)
    count = MAX_FRAMES if not math.isfinite(frames) else int(min(max(2.0, round(frames)),
                                                                  MAX_FRAMES))
    return np.linspace(t0, t1, count)


def _resample(t: np.ndarray, values: np.ndarray, tf: np.ndarray) -> np.ndarray:
    # A switch time appears twice; states are continuous there, so the
    # first of the two rows stands for both.
    keep = np.isfinite(t)
    if not keep.any():
        return np.full(tf.shape, np.nan)
    tu, first = np.unique(t[keep], return_index=True)
    return np.interp(tf, tu, values[keep][first])


def _auto_limits(xs: list[np.ndarray], ys: list[np.ndarray],
                 ground: float | None) -> tuple[tuple[float, float], tuple[float, float]]:
    x = np.concatenate([a[np.isfinite(a)] for a in xs] + [np.zeros(0)])
    y = np.concatenate([a[np.isfinite(a)] for a in ys] + [np.zeros(0)])
    if ground is not None:
        y = np.append(y, ground)

    def span(a: np.ndarray) -> tuple[float, float]:
        if a.size == 0:
            return -1.0, 1.0
        lo, hi = float(a.min()), float(a.max())
        width = hi - lo if hi > lo else max(1.0, abs(lo))
        return lo - MARGIN * width, hi + MARGIN * width

    return span(x), span(y)


def _fit_box(xlim: tuple[float, float], ylim: tuple[float, float],
             aspect: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """Widen the narrower range so width / height equals ``aspect`` (the
    axes' shape), so equal scales fill the frame instead of leaving bands."""
    (x0, x1), (y0, y1) = xlim, ylim
    w, h = x1 - x0, y1 - y0
    if w < aspect * h:
        pad = 0.5 * (aspect * h - w)
        x0, x1 = x0 - pad, x1 + pad
    else:
        pad = 0.5 * (w / aspect - h)
        y0, y1 = y0 - pad, y1 + pad
    return (x0, x1), (y0, y1)


def _clock(t: float) -> str:
    """A frame's time for its label: 2 decimals, or 4 digits when huge (a
    fixed-point 1e308 is a line of 300 digits, slow to draw on every frame)."""
    return f"{t:.2f}" if abs(t) < 1e6 else f"{t:.4g}"


def _phase_at(result: Result, tf: float) -> str:
    for phase in result.phases:
        if tf < phase.t_end:
            return phase.name
    return result.phases[-1].name if result.phases else ""


def _backdrop(fig: Figure, ax: Axes) -> Any:
    """Render the still parts once; the picture every frame starts from.

    The axes, ticks, grid, title and ground do not move; laying them out and
    drawing their text again on every frame would cost nearly all the
    rendering time, so the figure is laid out (from the measured size of
    its text, :func:`mpdopt_cli.report.figures.fit_layout`) and drawn once,
    and that picture (an Agg region) is kept.
    """
    from mpdopt_cli.report.figures import fit_layout

    fit_layout(fig)
    fig.canvas.draw()
    return fig.canvas.copy_from_bbox(fig.bbox)


class _Clock:
    """The frame's time and phase in the top left corner, written by pillow.

    Matplotlib draws text glyph by glyph in Python, which on every frame
    cost more than everything else that moves; pillow writes the same font
    (matplotlib's monospace, at its size in pixels) in one call.  The text's
    top sits where ``ax.text(0.02, 0.97, va="top")`` would put it.
    """

    FONT_PT = 9
    AT = (0.02, 0.97)

    def __init__(self, fig: Figure, ax: Axes) -> None:
        from matplotlib.font_manager import FontProperties, findfont
        from PIL import ImageDraw, ImageFont

        self._draw = ImageDraw.Draw
        # Whole pixels: pillow before 10.1 takes no fractional size.
        size = max(1, round(self.FONT_PT * fig.dpi / 72.0))
        self._font = ImageFont.truetype(findfont(FontProperties(family="monospace")),
                                        size=size, layout_engine=ImageFont.Layout.BASIC)
        x, y = ax.transAxes.transform(self.AT)
        height = fig.bbox.height
        # Matplotlib's "top" is the top of a tall letter ("l"); the text is
        # placed by its baseline, that far below.
        ascent = -self._font.getbbox("l", anchor="ls")[1]
        self._xy = (round(x), round(height - y + ascent))

    def write(self, frame: Any, text: str) -> None:
        self._draw(frame).text(self._xy, text, fill=(0, 0, 0), font=self._font,
                               anchor="ls")


class _GifFrames:
    """Frames of a GIF, each mapped onto the first frame's palette as it comes.

    The frames share their colours (a still backdrop and a few moving
    artists), so one palette serves all of them: quantising each frame on
    its own would be most of the cost of the GIF.  A frame is kept as one
    byte a pixel, so a long animation holds a quarter of its RGBA size.
    """

    def __init__(self) -> None:
        from PIL import Image

        self._image = Image
        self._palette = None
        self.frames: list = []

    def add(self, rgba: np.ndarray, clock: "_Clock | None" = None,
            text: str | None = None) -> None:
        """Add a frame; ``clock`` writes ``text`` on it first."""
        Image = self._image
        frame = Image.fromarray(rgba, "RGBA").convert("RGB")
        if clock is not None and text:
            clock.write(frame, text)
        if self._palette is None:
            self._palette = frame.quantize(colors=256, method=Image.Quantize.FASTOCTREE)
        self.frames.append(frame.quantize(palette=self._palette, dither=Image.Dither.NONE))

    def save(self, path: Path, fps: int) -> None:
        """Write a looping GIF through a temporary file, so ``path`` is never partial."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
        try:
            self.frames[0].save(tmp, format="GIF", save_all=True,
                                append_images=self.frames[1:], duration=int(1000 / fps),
                                loop=0)
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()


def render_animation(result: Result, spec_animation: Any, path: Path) -> int:
    """Draw the animation table of a problem over ``result``'s trajectory.

    Parameters
    ----------
    result : Result
        The trajectory (``t``, ``x``) and ``parameters``.
    spec_animation : dict or pydantic model
        The ``[output.animation]`` table: ``points``, ``segments``,
        ``circles``, ``xlim``, ``ylim``, ``fps``, ``time_label``, ``ground``.
    path : Path
        The GIF to write.

    Returns
    -------
    int
        The number of frames written: ``round(horizon * fps)``, at least 2.

    Raises
    ------
    ProblemError
        A mistake in the table, with its key path.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    plan = plan_animation(spec_animation, list(result.state_names), result.parameters,
                          file=result.source)
    t = np.asarray(result.t, dtype=float).reshape(-1)
    x = np.asarray(result.x, dtype=float).reshape(t.size, -1)
    tf = frame_times(t, plan.fps)
    px = {n: _resample(t, fx(t, x), tf) for n, (fx, _) in plan.points.items()}
    py = {n: _resample(t, fy(t, x), tf) for n, (_, fy) in plan.points.items()}
    radii = [_resample(t, fr(t, x), tf) for _, fr in plan.circles]

    fig = Figure(figsize=FIGSIZE_IN, dpi=DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    xs = list(px.values()) + [px[a] + s * r for (a, _), r in zip(plan.circles, radii)
                              for s in (-1, 1)]
    ys = list(py.values()) + [py[a] + s * r for (a, _), r in zip(plan.circles, radii)
                              for s in (-1, 1)]
    auto_x, auto_y = _auto_limits(xs, ys, plan.ground)
    xlim, ylim = plan.xlim or auto_x, plan.ylim or auto_y
    if not (plan.xlim or plan.ylim):
        xlim, ylim = _fit_box(xlim, ylim, BOX_ASPECT)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    # Equal scales on both axes: the box shrinks to the limits' proportions.
    ax.set_aspect("equal", adjustable="box")
    ax.grid(True, alpha=0.3)
    ax.set_title(result.problem, fontsize=10, parse_math=False)
    if plan.ground is not None:
        ax.axhline(plan.ground, color="0.35", linewidth=1.5)
    region = _backdrop(fig, ax)
    # Only what moves is drawn on each frame, on top of the backdrop, in the
    # order a full draw would use (z-order: circles, segments, then points
    # and the clock).
    patches = [Circle((0.0, 0.0), 1.0, fill=False, color="C1", linewidth=2)
               for _ in plan.circles]
    for patch in patches:
        ax.add_patch(patch)
    seg_lines = [ax.plot([], [], color="C0", linewidth=2.5, solid_capstyle="round")[0]
                 for _ in plan.segments]
    names = list(plan.points)
    markers = ax.plot([], [], "o", color="C3", markersize=5, zorder=3)[0]
    clock = _Clock(fig, ax) if plan.time_label else None
    canvas = fig.canvas
    gif = _GifFrames()
    for k in range(len(tf)):
        for line, (a, b) in zip(seg_lines, plan.segments):
            line.set_data([px[a][k], px[b][k]], [py[a][k], py[b][k]])
        for patch, (at, _), r in zip(patches, plan.circles, radii):
            patch.set_center((px[at][k], py[at][k]))
            patch.set_radius(abs(r[k]) if np.isfinite(r[k]) else 0.0)
        markers.set_data([px[n][k] for n in names], [py[n][k] for n in names])
        canvas.restore_region(region)
        for artist in (*patches, *seg_lines, markers):
            ax.draw_artist(artist)
        text = (f"t = {_clock(tf[k])} s  {_phase_at(result, tf[k])[:40]}"
                if clock is not None else None)
        gif.add(np.asarray(canvas.buffer_rgba()), clock, text)
    gif.save(path, min(plan.fps, MAX_PLAYBACK_FPS))
    return len(tf)
