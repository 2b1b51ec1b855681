"""``mpdopt check FILE``: validate and compile only; exit 0 or 2."""

from __future__ import annotations

from pathlib import Path

import sympy as sp
from rich import box
from rich.table import Table

from .. import api
from ..console import err, error_boundary, out, plain
from ..spec import load_problem
from ..symbolic.codegen import as_expr
from ..symbolic.compile import explicit_rhs


def _ops(expr) -> int:
    return int(sp.count_ops(as_expr(expr)))


def check_command(file: Path, overrides: list[str]) -> None:
    with error_boundary():
        problem = load_problem(file, overrides)
        prep = api.prepare(problem)
        sym = prep.compiled.symbolic
        # Everything below names what the file declares: printed as plain
        # text, never as markup, with control characters made visible.
        def say(text: str) -> None:
            out.print(plain(text))

        say(f"{problem.name}: valid, compiled in {prep.compile_s:.2f} s "
            f"({prep.backend.name} backend)")
        say(f"states   ({len(sym.state_names)}): {', '.join(sym.state_names)}")
        say(f"controls ({len(sym.control_names)}): {', '.join(sym.control_names) or '-'}"
            + ("  [smoothing on: optimised inputs are the rates "
               + ", ".join(str(s) for s in sym.u) + "]" if sym.smoothing else ""))
        if sym.parameters:
            say("parameters: " + ", ".join(f"{k} = {v:.6g}" for k, v in sym.parameters.items()))
        if problem.bounds:
            say("bounds: " + ", ".join(f"{k} in [{lo:g}, {hi:g}]"
                                       for k, (lo, hi) in problem.bounds.items()))
        if problem.horizon is not None or problem.time_weight:
            say(f"horizon: {problem.horizon if problem.horizon is not None else 'free'}"
                f", time_weight = {problem.time_weight:g}")
        table = Table(box=box.SIMPLE_HEAD, pad_edge=False,
                      caption=plain("ops: operation counts of f, L and Φ"))
        for column in ("phase", "t [s]", "steps", "duration", "form", "ops f/L/Φ"):
            table.add_column(plain(column), no_wrap=True)
        t0 = 0.0
        for ph in sym.phases:
            rhs = explicit_rhs(ph)
            dur = (f"opt [{ph.duration_bounds[0]:g}, {ph.duration_bounds[1]:g}]"
                   if ph.optimize_duration else "fixed")
            ops = "/".join(str(v) for v in (sum(sp.count_ops(e) for e in rhs),
                                            _ops(ph.running), _ops(ph.point)))
            table.add_row(*map(plain, (ph.name, f"{t0:g} - {t0 + ph.duration:g}",
                                       str(ph.steps), dur,
                                       "descriptor" if ph.mass is not None else "explicit",
                                       ops)))
            t0 += ph.duration
        out.print(table)
        err.print("ok", style="green")
