"""The tape backend against the specialised kernels: ``python bench/tape.py``.

Writes ``bench/tape.md``:

1. per sweep, in one warm process: J and ∇J (``Layout.fun``, what every
   line-search method calls once per iteration or more) and J alone
   (``Layout.cost``), on the numpy reference, the specialised numba kernels
   and the tape interpreter, for each problem; and how far the tape's J and
   ∇J are from the numba backend's;
2. fresh processes of ``mpdopt solve FILE --method lbfgs``: ``--backend
   tape`` on a cache folder that holds only the interpreter's machine code
   (the state of an installation that has solved any problem before, and
   meets this model for the first time), ``--backend tape`` on an empty
   cache folder (the installation's very first solve, which compiles the
   interpreter), and ``--backend numba`` on an empty cache folder (today's
   cost of a new model); J and iterations of each;
3. where a new model's time goes in one process (L-BFGS);
4. fresh processes of ``mpdopt solve FILE -q`` with the file's method and
   backend (``auto``: ddp, on the tape for a new model), against
   ``--backend numba`` on the same installation state (package functions
   compiled, the model new), and once the model's kernels are compiled.

Run from the repository root: ``.venv/bin/python bench/tape.py [--runs N]``
(numba's specialised kernels of the problems are compiled, or loaded from
the user's cache, for part 1).  Timings are of a shared machine: medians,
with the load average printed.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import timeit
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
PROBLEMS = [ROOT / "problems" / "cartpole-swingup.toml",
            ROOT / "problems" / "rover-upright-smooth.toml"]
BACKENDS = ("numpy", "numba", "tape")

sys.path.insert(0, str(HERE))
from timing import fmt_s, machine, table, write_keeping_section  # noqa: E402

#: The command line, with "tape" among the --backend choices where the
#: installed names do not list it yet.
CLI = ("import sys, mpdopt_cli.choices as c\n"
       "if 'tape' not in c.BACKEND_NAMES:\n"
       "    c.BACKEND_NAMES = (*c.BACKEND_NAMES, 'tape')\n"
       "sys.argv[0] = 'mpdopt'\n"
       "from mpdopt_cli.launch import main\n"
       "main()\n")


def per_call(fn, *, repeat: int = 7, min_s: float = 0.2) -> float:
    """Median CPU seconds per call of ``fn`` (process time: on a shared machine
    the wall clock also counts the other processes' turns on the cores)."""
    timer = timeit.Timer(fn, timer=time.process_time)
    number = max(1, int(min_s / max(timer.timeit(1), 1e-6)))
    return statistics.median(timer.timeit(number) / number for _ in range(repeat))


def per_sweep(path: Path) -> list[list[object]]:
    """Rows of table 1 for one problem."""
    import numpy as np

    from mpdopt_cli import api
    from mpdopt_cli.spec import load_problem

    rows, ref = [], None
    for name in BACKENDS:
        start = time.perf_counter()
        prep = api.Prepared(load_problem(path), name)
        build = time.perf_counter() - start
        layout = prep.layout
        w = layout.initial() + 0.01 * np.random.default_rng(0).standard_normal(layout.size)
        start = time.perf_counter()
        J, g = layout.fun(w)
        first = time.perf_counter() - start
        fun = per_call(lambda: layout.fun(w))
        cost = per_call(lambda: layout.cost(w))
        if name == "numba":
            ref = (J, g)
        diff = ""
        if name == "tape" and ref is not None:
            diff = (f"J {abs(J - ref[0]) / abs(ref[0]):.1e}, "
                    f"∇J {np.max(np.abs(g - ref[1])) / np.max(np.abs(ref[1])):.1e}")
        rows.append([path.stem, name, sum(prep.backend.steps), fmt_s(build), fmt_s(first),
                     fmt_s(fun), fmt_s(cost), diff])
    # the ratios to the specialised kernels
    numba_fun = _seconds(rows[1][5])
    for row in rows:
        row.insert(6, f"{_seconds(row[5]) / numba_fun:.1f}x")
    return rows


def _seconds(text: str) -> float:
    value, unit = text.split()
    return float(value) * {"s": 1.0, "ms": 1e-3, "µs": 1e-6}[unit]


def solve_process(path: Path, backend: str | None, cache: Path,
                  method: str | None = "lbfgs") -> dict:
    """One fresh ``mpdopt solve PATH --backend B --method M`` on cache folder ``cache``.

    ``backend`` or ``method`` None: the file's (``auto`` on the examples),
    and then ``-q`` instead of ``--json``, the command as a user types it
    (summary.json read from the results folder).
    """
    out = Path(tempfile.mkdtemp(prefix="mpdopt-tape-out-"))
    env = dict(os.environ, MPDOPT_CACHE_DIR=str(cache))
    args = [sys.executable, "-c", CLI, "solve", str(path), "--out", str(out / "r")]
    args += ["--backend", backend] if backend else []
    args += ["--method", method] if method else []
    args += ["--json"] if backend and method else ["-q"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    proc = subprocess.run(args, capture_output=True, text=True, env=env, cwd=ROOT, check=False)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    try:
        summary = (json.loads(proc.stdout) if "--json" in args
                   else json.loads((out / "r" / "summary.json").read_text()))
    except (OSError, ValueError):
        summary = None
    shutil.rmtree(out, ignore_errors=True)
    if proc.returncode not in (0, 1) or summary is None:
        raise RuntimeError(f"{backend} on {path.name}: exit {proc.returncode}\n{proc.stderr}")
    timings = summary.get("timings", {})
    return {"wall": wall, "cpu": (after.ru_utime - before.ru_utime)
            + (after.ru_stime - before.ru_stime),
            "J": summary.get("cost", summary.get("J")),
            "nit": summary.get("nit", summary.get("iterations")),
            "compile": timings.get("compile_s"), "solve": timings.get("solve_s"),
            "write": timings.get("write_s"), "backend": summary.get("backend"),
            "method": summary.get("method")}


def package_only(cache: Path) -> Path:
    """A cache folder with what ``cache`` has of numba's package functions alone.

    The state of an installation that has solved before (the interpreter,
    the generic Riccati recursion, the Cholesky routines compiled) and meets
    a new model: no model's source, tape or generated module.
    """
    fresh = Path(tempfile.mkdtemp(prefix="mpdopt-tape-cache-"))
    for sub in (cache / "numba").glob("*"):
        if sub.is_dir() and sub.name != "generated":
            shutil.copytree(sub, fresh / "numba" / sub.name)
    return fresh


#: Problems of table 4 (the default method, ddp).
DEFAULT_PROBLEMS = [ROOT / "problems" / "cartpole-swingup.toml",
                    ROOT / "problems" / "rover-upright.toml"]


def default_processes(path: Path, runs: int) -> list[list[object]]:
    """Rows of table 4: ``mpdopt solve PATH -q`` (method and backend auto) on a new model."""
    first = Path(tempfile.mkdtemp(prefix="mpdopt-tape-cache-"))
    results = {"auto, empty cache (first solve of the installation)":
               [solve_process(path, None, first, None)]}
    label = "auto, package functions cached, new model"
    results[label] = []
    for _ in range(runs):
        cache = package_only(first)
        results[label].append(solve_process(path, None, cache, None))
        shutil.rmtree(cache, ignore_errors=True)
    cache = package_only(first)
    results["--backend numba, package functions cached, new model"] = [
        solve_process(path, "numba", cache, None)]
    results["numba kernels cached (auto then picks numba)"] = [
        solve_process(path, None, cache, None) for _ in range(runs)]
    shutil.rmtree(cache, ignore_errors=True)
    shutil.rmtree(first, ignore_errors=True)
    rows = []
    for label, runs_ in results.items():
        med = {k: statistics.median(r[k] for r in runs_)
               for k in ("wall", "cpu", "compile", "solve", "write")}
        r0 = runs_[0]
        rows.append([path.stem, label, r0["backend"], len(runs_), fmt_s(med["wall"]),
                     fmt_s(med["cpu"]), fmt_s(med["compile"]), fmt_s(med["solve"]),
                     fmt_s(med["solve"] / max(r0["nit"], 1)), fmt_s(med["write"]),
                     f"{r0['J']:.14g}", r0["nit"]])
    return rows


DEFAULT_HEADER = ["problem", "run", "backend", "runs", "wall", "cpu", "compile", "solve",
                  "per iteration", "write", "J", "nit"]


def interpreter_only(cache: Path) -> Path:
    """A cache folder holding only what ``cache`` has of numba's package functions.

    After a tape solve on ``cache`` that is the interpreter (and L-BFGS's
    two-loop recursion): no model's source, tape or generated module.
    """
    fresh = Path(tempfile.mkdtemp(prefix="mpdopt-tape-cache-"))
    if (cache / "numba").is_dir():
        shutil.copytree(cache / "numba", fresh / "numba")
    return fresh


def processes(path: Path, runs: int) -> list[list[object]]:
    """Rows of table 2 for one problem."""
    rows = []
    first = Path(tempfile.mkdtemp(prefix="mpdopt-tape-cache-"))
    cases = [("tape, empty cache (first solve of the installation)", "tape", lambda: first)]
    results = {}
    label, backend, make = cases[0]
    results[label] = [solve_process(path, backend, make())]
    label = "tape, interpreter cached, new model"
    results[label] = []
    for _ in range(runs):
        cache = interpreter_only(first)
        results[label].append(solve_process(path, "tape", cache))
        shutil.rmtree(cache, ignore_errors=True)
    label = "numba, empty cache (new model)"
    cache = Path(tempfile.mkdtemp(prefix="mpdopt-tape-cache-"))
    results[label] = [solve_process(path, "numba", cache)]
    label2 = "numba, cached"
    results[label2] = [solve_process(path, "numba", cache) for _ in range(runs)]
    shutil.rmtree(cache, ignore_errors=True)
    shutil.rmtree(first, ignore_errors=True)
    for label, runs_ in results.items():
        wall = statistics.median(r["wall"] for r in runs_)
        cpu = statistics.median(r["cpu"] for r in runs_)
        comp = [r["compile"] for r in runs_ if r["compile"] is not None]
        rows.append([path.stem, label, len(runs_), fmt_s(wall), fmt_s(cpu),
                     fmt_s(statistics.median(comp)) if comp else "n/a",
                     f"{runs_[0]['J']:.10g}" if runs_[0]["J"] is not None else "n/a",
                     runs_[0]["nit"]])
    return rows


def probe(path: str, backend: str) -> None:
    """In a fresh process: where a solve's time goes (prints one JSON object).

    import (the command line and the API), load (the problem file), model
    (sympy model, derivatives and the numpy and numba sources:
    ``compile_model``), lower (the tape: ``model_program``; 0 for numba),
    backend (the rest of ``Prepared``: for numba the compile or load of its
    kernels), first (the first J and ∇J: loading the interpreter's machine
    code), solve (``api.solve`` by L-BFGS), all wall and CPU seconds.
    """
    out, wall, cpu = {}, time.perf_counter(), time.process_time()

    def lap(name):
        nonlocal wall, cpu
        w, c = time.perf_counter(), time.process_time()
        out[name] = (w - wall, c - cpu)
        wall, cpu = w, c

    import mpdopt_cli.cli  # noqa: F401
    from mpdopt_cli import api
    from mpdopt_cli.backends import tape_backend
    lap("import")
    problem = api.load_problem(path)
    problem.solver.method = "lbfgs"
    lap("load")
    spent = {"model": [0.0, 0.0], "lower": [0.0, 0.0]}

    def timed(fn, key):
        def wrapper(*args, **kwargs):
            w, c = time.perf_counter(), time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                spent[key][0] += time.perf_counter() - w
                spent[key][1] += time.process_time() - c
        return wrapper

    api.compile_model = timed(api.compile_model, "model")
    tape_backend.model_program = timed(tape_backend.model_program, "lower")
    prep = api.Prepared(problem, backend)
    lap("backend")
    out["backend"] = tuple(a - b - c for a, b, c in zip(out["backend"], spent["model"],
                                                       spent["lower"]))
    out["model"], out["lower"] = tuple(spent["model"]), tuple(spent["lower"])
    prep.layout.fun(prep.layout.initial())
    lap("first")
    result = api.solve(prep)
    lap("solve")
    out["nit"] = result.nit
    out["J"] = float(result.cost)
    print(json.dumps(out))


PROBE_KEYS = ("import", "load", "model", "lower", "backend", "first", "solve")


def probes(path: Path) -> list[list[object]]:
    """Rows of table 3: the probe of a new model, tape (interpreter cached) and numba."""
    first = Path(tempfile.mkdtemp(prefix="mpdopt-tape-cache-"))
    rows = []
    for label, backend, cache in (("tape, interpreter cached", "tape", None),
                                  ("numba, empty cache", "numba", first)):
        if cache is None:
            warm = Path(tempfile.mkdtemp(prefix="mpdopt-tape-cache-"))
            _run_probe(path, "tape", warm)  # the interpreter into this cache, then only it
            cache = interpreter_only(warm)
            shutil.rmtree(warm, ignore_errors=True)
        data = _run_probe(path, backend, cache)
        shutil.rmtree(cache, ignore_errors=True)
        rows.append([path.stem, label] + [f"{fmt_s(data[k][0])} ({fmt_s(data[k][1])})"
                                          for k in PROBE_KEYS]
                    + [f"{data['J']:.10g}", data["nit"]])
    return rows


def _run_probe(path: Path, backend: str, cache: Path) -> dict:
    env = dict(os.environ, MPDOPT_CACHE_DIR=str(cache))
    proc = subprocess.run([sys.executable, __file__, "--probe", str(path), backend],
                          capture_output=True, text=True, env=env, cwd=ROOT, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3, help="cached process runs (median)")
    parser.add_argument("--skip-processes", action="store_true")
    parser.add_argument("--default-only", action="store_true",
                        help="print table 4 (the default method on a new model) alone")
    parser.add_argument("--probe", nargs=2, metavar=("FILE", "BACKEND"),
                        help="(internal) time one solve's parts in this process")
    args = parser.parse_args()
    if args.probe:
        probe(*args.probe)
        return
    rows = []
    for path in DEFAULT_PROBLEMS if args.default_only or not args.skip_processes else []:
        rows += default_processes(path, args.runs)
    default = [] if not rows else ["## 4. The default method on a new model: `mpdopt solve FILE -q`", "",
               "Fresh processes, method and backend `auto` (ddp; the tape where the model's "
               "kernels are not compiled), results written as a user's solve writes them; "
               "`wall`, `cpu`: the whole process (median of the runs); `compile`, `solve`, "
               "`write`: summary.json's timings (wall); `per iteration`: solve over nit.", "",
               table(DEFAULT_HEADER, rows), ""]
    if args.default_only:
        print("\n".join([*machine(ROOT), "", *default]))
        return
    lines = ["# The tape backend: interpreted sweeps against the specialised kernels", "",
             "Generated by `bench/tape.py`; see its docstring for what each column is.", "",
             *machine(ROOT), ""]
    rows = []
    for path in PROBLEMS:
        rows += per_sweep(path)
    lines += ["## 1. Per sweep (warm process)", "",
              "`build`: `Prepared` (sympy model, code generation or lowering, the backend: "
              "for numba the load or compile of its kernels); `first`: the first J and ∇J "
              "(numba: loading the interpreter's or the kernels' machine code); "
              "`J, ∇J`: `Layout.fun`, median CPU time per call; `ratio`: that over numba's; "
              "`J`: `Layout.cost`.", "",
              table(["problem", "backend", "steps", "build", "first", "J, ∇J", "ratio",
                     "J alone", "tape vs numba"], rows), ""]
    if not args.skip_processes:
        rows = []
        for path in PROBLEMS:
            rows += processes(path, args.runs)
        lines += ["## 2. Fresh processes: `mpdopt solve FILE --method lbfgs`", "",
                  "`wall`, `cpu`: the whole process (median of the runs); `compile`: "
                  "summary.json's `timings.compile_s`; J and iterations from summary.json.",
                  "", table(["problem", "run", "runs", "wall", "cpu", "compile", "J", "nit"],
                            rows), ""]
        rows = []
        for path in PROBLEMS:
            rows += probes(path)
        lines += ["## 3. Where a new model's time goes (fresh process, L-BFGS, no results "
                  "written)", "", "Wall (CPU) seconds of each part; see `probe` in "
                  "`bench/tape.py`.", "",
                  table(["problem", "run", *PROBE_KEYS, "J", "nit"], rows), ""]
    lines += default
    write_keeping_section(HERE / "tape.md", "\n".join(lines), "Notes")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
