"""The work of ``mpdopt check FILE``: validate and compile only; exit 0 or 2.

``check`` refuses exactly the files that ``mpdopt solve FILE`` would refuse
before it starts optimising (exit 2, the same message), and compiles
nothing with numba: the kernels of the compiled backend are built, or
loaded from the cache, by the first solve.  What solve checks before its
first iteration, in its order, and where ``check`` does the same:

1. the file and its ``--set`` overrides (:func:`~mpdopt_cli.spec.load_problem`);
2. the file's results folder ``[output] dir``
   (:func:`~mpdopt_cli.report.folder.check_results_folder`);
3. the symbolic model and its derivatives (:func:`~mpdopt_cli.symbolic.build_model`,
   :func:`~mpdopt_cli.symbolic.compile_model`: parsing, parameter values, the
   mass matrix, the compile-cost limit, code generation);
4. the decision layout (:class:`~mpdopt_cli.backends.layout.Layout`) on the numpy
   reference, which compiles nothing, and the hard constraints
   (:class:`~mpdopt_cli.constraints.HardConstraints`);
5. the animation table (:func:`~mpdopt_cli.report.animation.plan_animation`);
6. whether the file's method applies (``method = "ddp"`` asked by name:
   :func:`mpdopt_cli.ddp.method.applicable`, the test a solve makes).

The backend name and every ``[solver]`` value are checked by the file's
schema in step 1.  Not checked: the default folder ``results/<name>`` that a
solve without ``--out`` or ``[output] dir`` writes, which depends on where
and how solve is run, not on the file.  The command and its options are in
:mod:`.check`, which imports this module when the command runs.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import sympy as sp
from rich import box
from rich.table import Table

from .. import constraints
from ..backends.layout import Layout
from ..backends.numpy_backend import NumpyBackend
from ..console import err, out, plain
from ..errors import ProblemError
from ..spec import load_problem
from ..symbolic import build_model, compile_model
from ..symbolic.codegen import as_expr
from ..symbolic.compile import explicit_rhs


def _ops(expr) -> int:
    return int(sp.count_ops(as_expr(expr)))


def _backend_name(requested: str) -> str:
    """The backend a solve would use, said without importing numba.

    ``"auto"`` where numba is installed runs a model on the tape until its
    compiled kernels are in the cache
    (:func:`mpdopt_cli.backends.tape_backend.auto_backend`); which of the two
    a given solve gets depends on the cache, which ``check`` does not read.
    """
    if requested != "auto":
        return f"{requested} backend"
    from importlib.util import find_spec  # finds numba without importing it
    if find_spec("numba") is None:
        return "numpy backend"
    return "backend auto: the tape until the model's numba kernels are compiled"


def validate(file: Path, overrides: list[str]):
    """Everything ``mpdopt solve FILE`` checks before it optimises.

    Returns
    -------
    problem : Problem
    compiled : CompiledModel
    layout : Layout
        Over the numpy reference backend.

    Raises
    ------
    ProblemError
        The first mistake, as ``mpdopt solve`` reports it.
    """
    problem = load_problem(file, overrides)
    if problem.output.dir:
        # The report modules load matplotlib: imported only where needed.
        from ..report.folder import check_results_folder
        check_results_folder(problem.output.dir, file=problem.source, key="output.dir")
    # As api.Prepared builds them (a test holds the two equal), on the numpy
    # reference: the api module loads numba and scipy's optimisers.
    hard = constraints.has_hard_constraints(problem)
    compiled = compile_model(build_model(constraints.soft_problem(problem) if hard else problem))
    sym = compiled.symbolic
    bounded = bool(np.isfinite(sym.control_lower).any() or np.isfinite(sym.control_upper).any())
    layout = Layout(NumpyBackend(compiled), node_controls=sym.smoothing and bounded)
    if hard:  # the constraints' own checks; sets layout.node_terms
        constraints.HardConstraints(problem, sym, layout)
    if not isinstance(problem.output.animation, bool):
        from ..report.animation import plan_animation
        plan_animation(problem.output.animation, list(problem.states), sym.parameters,
                       file=problem.source)
    if problem.solver.method == "ddp":
        # Asked by name, ddp must apply ("auto" falls back on lbfgs).  Its
        # module loads numba (it compiles nothing here): only for such files.
        from ..ddp.method import StagewiseNewton
        StagewiseNewton.require(layout)
    return problem, compiled, layout


def run_check(file: Path, overrides: list[str]) -> None:
    """Everything ``mpdopt check`` does: :func:`validate`, then print what the file declares.

    Raises
    ------
    ProblemError
        The first mistake, as ``mpdopt solve`` reports it.
    """
    start = time.perf_counter()
    problem, compiled, _ = validate(file, overrides)
    seconds = time.perf_counter() - start
    sym = compiled.symbolic
    # Everything below names what the file declares: printed as plain
    # text, never as markup, with control characters made visible.
    def say(text: str) -> None:
        out.print(plain(text))

    say(f"{problem.name}: valid, compiled in {seconds:.2f} s (method "
        f"{problem.solver.method}, {_backend_name(problem.solver.backend)})")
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
