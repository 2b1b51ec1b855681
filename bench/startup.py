"""Start-up of the command line, in fresh processes: ``python bench/startup.py``.

Writes ``bench/startup.md``:

1. process wall of ``mpdopt --help``, ``mpdopt schema`` and ``mpdopt check FILE``
   (median of 5), and which heavy libraries each imported;
2. ``mpdopt solve FILE`` on an empty cache (``MPDOPT_CACHE_DIR`` a new
   temporary folder) and cached (a second process on that folder), split
   into import, load, model (sympy model and code generation), compile
   (compiled backend and the method's kernels), first solve, write (results
   folder: of which figures and animation), and the process wall of the
   real command (cold: one run; cached: median of 5);
3. CasADi's process on the same problems (``casadi_ref.py``): import casadi,
   load (mpdopt's file reader and sympy model, which the transcription
   starts from), build the NLP, solve with Ipopt, process wall; skipped when
   casadi is not installed (the bench extra).

Run from the repository root: ``.venv/bin/python bench/startup.py [--runs N]``.
The numbers are of this machine as it is while the bench runs: the load
average is printed with them, and each process's CPU time (user + system)
beside its wall, which a busy machine inflates less.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
PROBLEMS = [ROOT / "problems" / "cartpole-swingup.toml", ROOT / "problems" / "rover-upright.toml"]
MPDOPT = Path(sys.executable).with_name("mpdopt")
#: Libraries whose import alone costs more than a light command may take.
HEAVY = ("numba", "matplotlib", "scipy.optimize", "sympy", "numpy")

sys.path.insert(0, str(HERE))
from timing import fmt_s, machine, table  # noqa: E402


# --- probes: run in a fresh interpreter, print one JSON object -----------------------

def probe_mpdopt(path: str, out: str) -> dict:
    """Time the phases of ``mpdopt solve PATH --out OUT`` as the command runs them.

    The solve command itself runs (:func:`mpdopt_cli.commands.solve.run_solve`);
    its steps are timed by wrapping the functions it calls, so nothing is
    done twice and nothing is skipped.  Each phase: wall and CPU seconds.
    """
    start, cpu = time.perf_counter(), time.process_time()
    import mpdopt_cli.cli  # noqa: F401  (what the console script imports first)
    from mpdopt_cli import api
    from mpdopt_cli.commands import _solve as command
    from mpdopt_cli.report import folder
    times: dict[str, list[float]] = {
        "import": [time.perf_counter() - start, time.process_time() - cpu]}

    def timed(owner, name: str, key: str) -> None:
        inner = getattr(owner, name)

        def wrapper(*args, **kwargs):
            t, c = time.perf_counter(), time.process_time()
            try:
                return inner(*args, **kwargs)
            finally:
                spent = times.setdefault(key, [0.0, 0.0])
                spent[0] += time.perf_counter() - t
                spent[1] += time.process_time() - c
        setattr(owner, name, wrapper)

    timed(command, "load_problem", "load")
    timed(api, "build_model", "model")
    timed(api, "compile_model", "model")
    timed(api, "prepare", "prepare")
    timed(api, "solve", "solve")
    timed(api, "write_results", "write")
    timed(folder, "draw_figures", "figures")
    timed(folder, "render_animation", "animation")
    code = command.run_solve(Path(path), out=Path(out), quiet=True)
    prepare, model = times.pop("prepare"), times.get("model", [0.0, 0.0])
    times["compile"] = [prepare[0] - model[0], prepare[1] - model[1]]
    summary = json.loads((Path(out) / "summary.json").read_text())
    return {"times": times, "code": code, "cost": summary["cost"],
            "iterations": summary["iterations"], "in_process_s": time.perf_counter() - start}


def probe_casadi(path: str) -> dict:
    """Time CasADi's process: import, the sympy model it starts from, build, solve."""
    start, cpu = time.perf_counter(), time.process_time()
    import casadi  # noqa: F401
    times = {"import": [time.perf_counter() - start, time.process_time() - cpu]}
    t, c = time.perf_counter(), time.process_time()
    from casadi_ref import solve_casadi  # translates the sympy model into SX

    from mpdopt_cli.spec import load_problem
    from mpdopt_cli.symbolic import build_model
    model = build_model(load_problem(path))
    times["load"] = [time.perf_counter() - t, time.process_time() - c]
    c = time.process_time()
    res = solve_casadi(model)
    # build_s and solve_s are wall times; the CPU of both together
    times["build"], times["solve"] = [res.build_s, float("nan")], [res.solve_s, float("nan")]
    times["build+solve cpu"] = [time.process_time() - c] * 2
    return {"times": times, "cost": res.cost, "iterations": res.iterations,
            "success": res.success, "in_process_s": time.perf_counter() - start}


# --- the bench ------------------------------------------------------------------------

#: CPU seconds (user + system) of the last command :func:`run` ran.
LAST_CPU = [0.0]


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run(cmd: list[str], env: dict | None = None, cwd: Path = ROOT) -> tuple[float, str]:
    """Process wall of one command, and its stdout (its CPU time in LAST_CPU)."""
    cpu = _children_cpu()
    start = time.perf_counter()
    proc = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - start
    LAST_CPU[0] = _children_cpu() - cpu
    if proc.returncode not in (0, 1):
        raise RuntimeError(f"{' '.join(map(str, cmd))} exited {proc.returncode}:\n"
                           f"{proc.stderr[-2000:]}")
    return wall, proc.stdout


def cell(pair: list[float]) -> str:
    """"wall (CPU)" of one phase."""
    wall, cpu = pair
    return fmt_s(wall) if cpu != cpu else f"{fmt_s(wall)} ({fmt_s(cpu)})"


def median_wall(cmd: list[str], runs: int, env: dict | None = None) -> str:
    """"wall (CPU)": medians over ``runs`` processes."""
    walls, cpus = [], []
    for _ in range(runs):
        walls.append(run(cmd, env)[0])
        cpus.append(LAST_CPU[0])
    return f"{fmt_s(statistics.median(walls))} ({fmt_s(statistics.median(cpus))})"


def imported(args: list[str], env: dict) -> list[str]:
    """The heavy libraries a command imports (its modules, listed at exit)."""
    code = ("import sys; sys.argv = ['mpdopt'] + sys.argv[1:]\n"
            "from mpdopt_cli.launch import main\n"
            "try:\n    main()\nexcept SystemExit:\n    pass\n"
            f"print('\\nheavy:', *(m for m in {HEAVY!r} if m in sys.modules), file=sys.stderr)")
    proc = subprocess.run([sys.executable, "-c", code, *args], env=env, cwd=ROOT,
                          capture_output=True, text=True)
    lines = [line for line in proc.stderr.splitlines() if line.startswith("heavy:")]
    return lines[-1].split()[1:] if lines else ["(not known: the command failed)"]


def section_light(runs: int, env: dict) -> str:
    rows = []
    for args in (["--help"], ["schema"], ["check", "problems/lq-double-integrator.toml"],
                 ["check", str(PROBLEMS[0].relative_to(ROOT))],
                 ["check", str(PROBLEMS[1].relative_to(ROOT))]):
        run([str(MPDOPT), *args], env)  # the model of check cached, as in an edit loop
        wall = median_wall([str(MPDOPT), *args], runs, env)
        rows.append([f"`mpdopt {' '.join(args)}`", wall,
                     ", ".join(imported(args, env)) or "none of them"])
    # Floors: what any such command pays before its own work.
    for what, code in (("Python alone", "pass"), ("import typer", "import typer"),
                       ("import what check needs", "import typer, pydantic, numpy, sympy, rich.table")):
        wall = median_wall([sys.executable, "-c", code], runs, env)
        rows.append([f"floor: {what} (`python -c \"{code}\"`)", wall, ""])
    return table(["command", f"process wall (CPU), median of {runs}",
                  "heavy libraries imported (of " + ", ".join(HEAVY) + ")"], rows)


def section_solve(runs: int) -> str:
    rows = []
    keys = ("import", "load", "model", "compile", "solve", "write")
    for path in PROBLEMS:
        with tempfile.TemporaryDirectory(prefix="mpdopt-startup-") as tmp:
            env = dict(os.environ, MPDOPT_CACHE_DIR=str(Path(tmp) / "cache"))
            for label in ("cold (empty cache)", "cached"):
                wall, out = run([sys.executable, __file__, "--probe", "mpdopt", str(path),
                                 str(Path(tmp) / "probe")], env)
                probe_cpu = LAST_CPU[0]
                r = json.loads(out.strip().splitlines()[-1])
                t = r["times"]
                if label == "cached":
                    command = [str(MPDOPT), "solve", str(path), "--out", str(Path(tmp) / "cli"),
                               "--quiet"]
                    cli_note = f"{median_wall(command, runs, env)}, median of {runs}"
                else:  # a second empty cache, so the real command compiles too
                    cold = dict(env, MPDOPT_CACHE_DIR=str(Path(tmp) / "cache-cli"))
                    cli_wall = run([str(MPDOPT), "solve", str(path), "--out",
                                    str(Path(tmp) / "cli"), "--quiet"], cold)[0]
                    cli_note = f"{fmt_s(cli_wall)} ({fmt_s(LAST_CPU[0])}), one run"
                none = [0.0, 0.0]
                rows.append([path.stem, label, *(cell(t.get(k, none)) for k in keys),
                             f"{cell(t.get('figures', none))} + {cell(t.get('animation', none))}",
                             f"{fmt_s(wall)} ({fmt_s(probe_cpu)})", cli_note,
                             f"{r['cost']:.10g} / {r['iterations']}"])
    return table(["problem", "cache", "import", "load", "model", "compile", "first solve",
                  "write", "of which figures + animation", "probe process wall (CPU)",
                  "`mpdopt solve` process wall (CPU)", "J / iterations"], rows)


def section_casadi() -> str:
    check = subprocess.run([sys.executable, "-c", "import casadi"], capture_output=True)
    if check.returncode != 0:
        return ("casadi is not installed in this environment (`pip install -e '.[bench]'`); "
                "its column is left out.")
    rows = []
    for path in PROBLEMS:
        wall, out = run([sys.executable, __file__, "--probe", "casadi", str(path)])
        r = json.loads(out.strip().splitlines()[-1])
        t = r["times"]
        rows.append([path.stem, *(cell(t[k]) for k in ("import", "load", "build", "solve")),
                     fmt_s(t["build+solve cpu"][0]), f"{fmt_s(wall)} ({fmt_s(LAST_CPU[0])})",
                     f"{r['cost']:.10g} / {r['iterations']}"])
    return table(["problem", "import casadi", "load (file, sympy model, translation)",
                  "build NLP", "solve (Ipopt)", "CPU of build + solve", "process wall (CPU)",
                  "J / iterations"], rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5, help="Repeats of each median.")
    parser.add_argument("--probe", nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.probe:
        kind, *rest = args.probe
        result = probe_mpdopt(*rest) if kind == "mpdopt" else probe_casadi(*rest)
        print(json.dumps(result))
        return
    header = machine(ROOT)
    with tempfile.TemporaryDirectory(prefix="mpdopt-startup-") as tmp:
        env = dict(os.environ, MPDOPT_CACHE_DIR=str(Path(tmp) / "cache"))
        light = section_light(args.runs, env)
    solve = section_solve(args.runs)
    casadi = section_casadi()
    load = os.getloadavg()
    text = "\n".join([
        "# Start-up of the command line (`bench/startup.py`)", "",
        *header,
        f"- load average at the end: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}", "",
        "Fresh processes throughout.", "",
        "## 1. Commands that never solve", "", light, "",
        "## 2. `mpdopt solve`, cold and cached", "",
        "Phases timed inside the solve command as it runs (`run_solve`): import (the command "
        "line and the solve command's modules), load (file and `--set`), model (sympy model "
        "and code generation, or their cache), compile (compiled backend and the method's "
        "kernels: numba compiles, or loads its cache), first solve, write (the results folder). "
        "Each cell is wall (CPU) seconds. "
        "The probe's process wall includes the interpreter's start and exit; the last wall is "
        "the real `mpdopt solve FILE --out DIR --quiet`.", "", solve, "",
        "## 3. CasADi + Ipopt, same problems, fresh process", "", casadi, "",
    ])
    (HERE / "startup.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
