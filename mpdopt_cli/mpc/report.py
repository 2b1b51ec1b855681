"""The results folder of a closed loop (docs/format.md §8).

``closed_loop.csv``, ``closed_loop_states.png``, ``closed_loop_controls.png``,
``solve_times.png``, ``animation.gif`` of the closed loop when the problem
has an ``[output.animation]`` table, with ``--runs`` also ``runs.csv`` and
``runs.png``, and last ``summary.json``.  The folder is checked and written
with the rules of ``mpdopt solve`` (:mod:`mpdopt_cli.report.folder`): into a
temporary sibling, renamed into place, Ctrl-C held during the write, and a
figure that cannot be drawn is reported in ``summary.json``.
"""

from __future__ import annotations

import csv
import io
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Sequence

import numpy as np

from ..report.animation import ANIMATION_NAME, render_animation
from ..report.figures import _state_bounds
from ..report.figures import (BOUNDARY_STYLE, GUARD_STYLE, TIME_LABEL, axis_label,
                              new_figure, plain_label, save_figure)
from ..report.folder import (animation_table, check_results_folder, draw_or_record,
                             staged_folder)
from ..report.summary import SUMMARY_NAME, json_safe
from .result import MpcResult

CLOSED_LOOP_NAME = "closed_loop.csv"
RUNS_NAME = "runs.csv"
FIGURES = ("closed_loop_states.png", "closed_loop_controls.png", "solve_times.png")
RUNS_FIGURE = "runs.png"

_CLOSED = {"color": "C0", "linewidth": 1.6, "label": "closed loop"}
_OPEN = {"color": "C3", "linewidth": 1.2, "linestyle": "--", "label": "open-loop replay"}
_PLAN = {"color": "0.35", "linewidth": 1.0, "linestyle": ":", "label": "first plan"}


def _number(value: float) -> str:
    """Full precision (17 significant digits, as ``repr``), empty for none."""
    return "" if value is None else repr(float(value))


def closed_loop_rows(result: MpcResult) -> tuple[list[str], list[list[str]]]:
    """Header and rows of ``closed_loop.csv``: one per sample and one at the end."""
    states, controls = result.state_names, result.control_names
    header = (["t", "phase"] + states + [f"{s}_measured" for s in states] + controls
              + ([f"{c}_rate" for c in controls] if result.v is not None else [])
              + ["solve_s", "iterations", "converged"])
    rows = []
    S = result.samples
    for k in range(len(result.t)):
        row = [_number(result.t[k]), result.phase[k]]
        row += [_number(v) for v in result.x[k]] + [_number(v) for v in result.x_measured[k]]
        row += [_number(v) for v in result.u[k]]
        if result.v is not None:
            row += [_number(v) for v in result.v[k]]
        if k < S:
            row += [_number(result.solve_s[k]), str(int(result.iterations[k])),
                    "true" if result.converged[k] else "false"]
        else:
            row += ["", "", ""]
        rows.append(row)
    return header, rows


def write_closed_loop(result: MpcResult, path: Path) -> Path:
    header, rows = closed_loop_rows(result)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    path.write_text(buf.getvalue(), encoding="utf-8")
    return path


def write_mpc_summary(result: MpcResult, path: Path) -> Path:
    import json
    data = json_safe(result.summary())
    path.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return path


#: Columns of ``runs.csv``, one row per seed.
RUN_COLUMNS = ("seed", "status", "closed_loop_cost", "open_loop_cost", "failures",
               "deadline_misses", "solve_median_s", "solve_max_s", "message")


def run_record(result: MpcResult) -> dict[str, Any]:
    """One row of ``runs.csv`` (and of summary.json's ``runs``)."""
    stats = result.solve_time_stats()
    record = {"seed": result.seed, "status": result.status,
              "closed_loop_cost": result.closed_loop_cost,
              "open_loop_cost": result.open_loop_cost, "failures": result.failures,
              "deadline_misses": result.deadline_misses,
              "solve_median_s": stats["median"], "solve_max_s": stats["max"],
              "message": result.message}
    if result.constraint_violation is not None:  # hard constraints, on the plant
        record["constraint_violation"] = result.constraint_violation
        record["open_loop_constraint_violation"] = result.open_loop_constraint_violation
    for r in result.final_residuals:
        record[f"residual_{r['phase']}_closed_loop"] = r["closed_loop"]
        record[f"residual_{r['phase']}_open_loop"] = r["open_loop"]
    return record


def write_runs(records: Sequence[dict[str, Any]], path: Path) -> Path:
    columns = list(RUN_COLUMNS)
    for rec in records:
        columns += [k for k in rec if k not in columns]
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for rec in records:
        writer.writerow([_cell(rec.get(c)) for c in columns])
    path.write_text(buf.getvalue(), encoding="utf-8")
    return path


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    return str(value)


# --- figures ------------------------------------------------------------------------


def draw_closed_loop_states(result: MpcResult, path: Path) -> Path:
    """One axis per state: closed loop, open-loop replay, first plan, measurements."""
    names = result.state_names
    fig, axes = new_figure(len(names))
    for i, (ax, name) in enumerate(zip(axes, names)):
        _overlay(ax, result, lambda tr: tr.x[:, i], steps=False)
        ax.plot(result.t, result.x_measured[:, i], ".", color="C0", markersize=3,
                alpha=0.6, label="measured" if i == 0 else None)
        ax.set_ylabel(axis_label(name))
    if result.constraint_state_bounds:  # the file's hard state bounds, dashed
        _state_bounds([(None, result)], list(names), axes)
    axes[-1].set_xlabel(TIME_LABEL)
    _finish(fig, axes, result, "closed-loop states")
    return save_figure(fig, path)


def draw_closed_loop_controls(result: MpcResult, path: Path) -> Path:
    """One axis per control, held on each step."""
    names = result.control_names
    fig, axes = new_figure(max(1, len(names)))
    for i, (ax, name) in enumerate(zip(axes, names)):
        _overlay(ax, result, lambda tr: tr.u[:, i], steps=result.v is None)
        ax.set_ylabel(axis_label(name))
    axes[-1].set_xlabel(TIME_LABEL)
    _finish(fig, axes, result, "closed-loop controls")
    return save_figure(fig, path)


def _overlay(ax, result: MpcResult, column, *, steps: bool) -> None:
    draw = "post" if steps else None
    for traj, style in ((result.first_plan, _PLAN), (result.open_loop, _OPEN),
                        (result.closed_loop, _CLOSED)):
        if traj is None or not len(traj.t):
            continue
        label = style["label"] if ax is ax.figure.axes[0] else None
        kw = {k: v for k, v in style.items() if k != "label"}
        finite = np.isfinite(column(traj))
        if draw:
            ax.step(traj.t[finite], column(traj)[finite], where="post", label=label, **kw)
        else:
            ax.plot(traj.t[finite], column(traj)[finite], label=label, **kw)


#: Legend entries of the plant's decided switches (section 7's guard, section 5's commanded).
SWITCH_LABELS = {"guard": "guard", "switch": "switch"}


def _finish(fig, axes, result: MpcResult, what: str) -> None:
    t_end = float(result.t[-1]) if len(result.t) else 1.0
    axes[0].set_xlim(0.0, t_end if t_end > 0 else 1.0)
    decided = list(zip(result.switch_times or [], result.switch_kinds or []))
    for ph in result.phases[:-1]:  # a fixed duration's end: dashed, as in states.png
        if 0 < ph.t_end < t_end and not any(abs(ph.t_end - ts) <= 1e-12 for ts, _ in decided):
            for ax in axes:
                ax.axvline(ph.t_end, **BOUNDARY_STYLE)
    # The plant's own switch times, dotted (states.png's style for a guard),
    # one legend entry per kind.
    labelled = set()
    for ts, kind in decided:
        for k, ax in enumerate(axes):
            label = SWITCH_LABELS.get(kind, kind) if k == 0 and kind not in labelled else None
            ax.axvline(ts, **GUARD_STYLE, label=label)
        labelled.add(kind)
    fig.suptitle(plain_label(f"{result.problem}: {what} ({result.mode}, Ts = "
                             f"{result.sample_time:g} s, seed {result.seed})", 90))
    axes[0].legend(fontsize=8, ncols=4, loc="best", framealpha=0.8)


def draw_solve_times(result: MpcResult, path: Path) -> Path:
    """Each sample's solve time against Ts (the first plan marked apart)."""
    fig, axes = new_figure(1)
    ax = axes[0]
    s = np.asarray(result.solve_s, float) * 1e3
    t = np.asarray(result.t[:len(s)], float)
    if len(s) > 1:
        ax.plot(t[1:], s[1:], "o-", color="C0", markersize=3, linewidth=0.8,
                label="solve per sample")
    if len(s):
        ax.plot(t[:1], s[:1], "s", color="C1", label="first plan (before the loop)")
    ax.axhline(result.sample_time * 1e3, color="C3", linestyle="--",
               label=f"Ts = {result.sample_time * 1e3:g} ms")
    positive = s[s > 0]
    if len(positive) and positive.max() / max(positive.min(), 1e-12) > 50:
        ax.set_yscale("log")
    ax.set_ylabel("solve time [ms]")
    ax.set_xlabel(TIME_LABEL)
    stats = result.solve_time_stats()
    med = stats["median"]
    fig.suptitle(plain_label(
        f"{result.problem}: solve times (median {0 if med is None else med * 1e3:.3g} ms, "
        f"{result.deadline_misses} deadline misses)", 90))
    ax.legend(fontsize=8, ncols=3, loc="best", framealpha=0.8)
    return save_figure(fig, path)


def draw_runs(records: Sequence[dict[str, Any]], path: Path) -> Path:
    """The spread over seeds: closed-loop and open-loop cost, and final residuals."""
    res_keys = sorted({k for r in records for k in r if k.startswith("residual_")})
    fig, axes = new_figure(1 + (1 if res_keys else 0), sharex=False)
    seeds = [r["seed"] for r in records]

    def values(key):
        return np.array([np.nan if r.get(key) is None else float(r[key]) for r in records])

    from matplotlib.ticker import MaxNLocator
    ax = axes[0]
    costs = []
    for key, style in (("closed_loop_cost", _CLOSED), ("open_loop_cost", _OPEN)):
        v = values(key)
        costs.append(v)
        ax.plot(seeds, v, "o", color=style["color"], label=style["label"])
        if np.isfinite(v).any():
            ax.axhline(np.nanmedian(v), color=style["color"], linewidth=0.8, alpha=0.6)
    every = np.concatenate(costs)
    every = every[np.isfinite(every)]
    if len(every) and every.min() > 0 and every.max() / every.min() > 100:
        ax.set_yscale("log")  # a replay that misses can cost orders of magnitude more
    ax.set_ylabel("J")
    ax.set_xlabel("seed")
    ax.legend(fontsize=8)
    if len(res_keys):
        ax = axes[1]
        phases = sorted({k.removeprefix("residual_").rsplit("_", 2)[0] for k in res_keys})
        for j, phase in enumerate(phases):
            for which, style in (("closed_loop", _CLOSED), ("open_loop", _OPEN)):
                v = values(f"residual_{phase}_{which}")
                ax.plot(seeds, v, "osD^v"[j % 5], color=style["color"],
                        label=plain_label(f"{phase}: {style['label']}"))
        ax.set_yscale("log")
        ax.set_ylabel("final |f|")
        ax.set_xlabel("seed")
        ax.legend(fontsize=8)
    for ax in axes:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.suptitle(plain_label(f"spread over {len(records)} runs (seeds {min(seeds)} to "
                             f"{max(seeds)})", 90))
    return save_figure(fig, path)


def _animation_view(result: MpcResult) -> SimpleNamespace:
    """The closed loop's trajectory as the animation reads a Result."""
    traj = result.closed_loop
    return SimpleNamespace(t=traj.t, x=traj.x, state_names=result.state_names,
                           parameters=result.parameters, source=result.source,
                           problem=result.problem, phases=result.phases)


# --- the folder ---------------------------------------------------------------------


def write_mpc_results(result: MpcResult, folder: str | Path, *, figures: bool = True,
                      animation: bool = True, runs: Sequence[dict[str, Any]] | None = None,
                      started: float | None = None, on_warning=None) -> Path:
    """Write the results folder of a closed loop.

    Parameters
    ----------
    result : MpcResult
        The loop (its ``timings["write_s"]`` and, with ``started``,
        ``wall_time_s`` are set here).
    folder : str or Path
        Replaced only when mpdopt wrote it
        (:func:`~mpdopt_cli.report.folder.check_results_folder`).
    figures, animation : bool
        Draw the PNG figures, and ``animation.gif`` when the problem has one.
    runs : list of dict, optional
        With ``--runs``: one record per seed (:func:`run_record`) for
        ``runs.csv`` and ``runs.png``.
    started : float, optional
        ``time.perf_counter()`` at the start of the command.
    on_warning : callable, optional
        Called with a message for each figure that could not be drawn.
    """
    start = time.perf_counter()
    folder = check_results_folder(folder)
    if runs is not None:
        result.runs = [json_safe(r) for r in runs]
    with staged_folder(folder) as tmp:
        write_closed_loop(result, tmp / CLOSED_LOOP_NAME)
        if runs is not None:
            write_runs(runs, tmp / RUNS_NAME)
        errors: list[str] = []
        if figures:
            for name, draw in zip(FIGURES, (draw_closed_loop_states,
                                            draw_closed_loop_controls, draw_solve_times)):
                draw_or_record(name, lambda d=draw, n=name: d(result, tmp / n), errors,
                               on_warning)
            if runs is not None:
                draw_or_record(RUNS_FIGURE, lambda: draw_runs(runs, tmp / RUNS_FIGURE), errors,
                               on_warning)
        table = animation_table(result) if animation else None
        if table is not None and len(result.closed_loop.t) > 1:
            draw_or_record(ANIMATION_NAME, lambda: render_animation(
                _animation_view(result), table, tmp / ANIMATION_NAME), errors, on_warning)
        result.report_errors = errors
        result.timings["write_s"] = time.perf_counter() - start
        if started is not None:
            result.wall_time_s = time.perf_counter() - started
        write_mpc_summary(result, tmp / SUMMARY_NAME)
    return folder
