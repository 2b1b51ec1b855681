"""mpdopt benchmark: timings only (``make bench``), written to bench/results.md.

Sections (all measured in one run):

1. time to solution and J of sd, cg, lbfgs and (where it applies) ddp on
   every problems/*.toml, and of
   CasADi + Ipopt on the same discrete problem (see ``casadi_ref.py``);
2. one forward sweep and one forward + adjoint sweep per problem;
3. the forward sweep against a hand-written numba RK4 loop (cart-pole);
4. time and peak memory per evaluation for 10² to 10⁵ steps (cart-pole);
5. compile time, cold (empty cache, fresh interpreter) and cached;
6. batched numpy sweeps against B, and lock-step solves of a sweep.

Run: ``.venv/bin/python bench/run.py [--quick]`` from the repository root.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

from mpdopt_cli import load_problem, prepare, solve  # noqa: E402
from mpdopt_cli.ddp.method import applicable  # noqa: E402
from timing import fmt_s, machine, per_call, repeated, table  # noqa: E402

#: Iteration cap of steepest descent and CG (L-BFGS keeps the file's max_iter).
FIRST_ORDER_CAP = 2000
#: Step counts of sections 3 and 4.
SIZES = (100, 1000, 10_000, 100_000)
CARTPOLE = ROOT / "problems" / "cartpole-swingup.toml"


def _converged(res) -> str:
    if res.success:
        return "yes"
    if res.status == 1:
        return f"not converged ({res.nit} it)"
    return f"failed: {res.message}"


def section_solve(paths: list[Path], cap: int) -> tuple[str, dict]:
    """Section 1: time to solution of mpdopt's optimisers and of CasADi + Ipopt."""
    try:
        from casadi_ref import solve_casadi
    except ImportError as err:  # the bench extra is not installed
        solve_casadi, casadi_missing = None, str(err)
    rows, notes, solved = [], [], {}
    for path in paths:
        name = path.stem
        try:
            prep = prepare(load_problem(path), backend="numba")
            ls = prep.problem.solver.line_search
            results = {}
            methods = ("sd", "cg", "lbfgs") + (("ddp",) if applicable(prep.layout) is None
                                               else ())
            for method in methods:
                limit = None if method == "lbfgs" else min(cap, prep.problem.solver.max_iter)
                runs = []
                res, _ = repeated(lambda: runs.append(solve(prep, method=method,
                                                            max_iter=limit)) or runs[-1],
                                  min_total_s=0.5, max_repeats=5)
                # the median solve_s of the repeats (one run is at the mercy of the machine)
                res.timings["solve_s"] = float(np.median([r.timings["solve_s"] for r in runs]))
                results[method] = res
        except Exception as err:  # report and go on: one bad file must not stop the bench
            notes.append(f"- `{name}` skipped: mpdopt could not solve it "
                         f"({type(err).__name__}: {err})")
            continue
        if results["lbfgs"].failure is not None or not np.isfinite(results["lbfgs"].cost):
            notes.append(f"- `{name}` skipped: the L-BFGS solve failed "
                         f"({results['lbfgs'].message})")
            continue
        solved[name] = (prep, results["lbfgs"])
        ref, ref_note = None, ""
        if solve_casadi is None:
            ref_note = f"casadi not importable ({casadi_missing})"
        else:
            try:
                ref = solve_casadi(prep.compiled.symbolic, repeats=5, min_total_s=1.0)
                w = prep.layout.join(ref.controls, ref.durations)
                gap = (prep.layout.cost(w) - ref.cost) / abs(ref.cost)
                notes.append(f"- `{name}`: CasADi build {fmt_s(ref.build_s)}, start: "
                             f"{ref.init}; mpdopt's J at Ipopt's controls differs from "
                             f"Ipopt's J by {gap:.1e} (relative): the same discrete problem")
            except Exception as err:  # a construct the translator lacks, say so
                ref_note = f"{type(err).__name__}: {err}"
        if ref_note:
            notes.append(f"- `{name}`: no CasADi reference ({ref_note})")
        for method in methods:
            res = results[method]
            t = res.timings["solve_s"]
            search = "rollout" if method == "ddp" else ls
            rows.append([name, f"mpdopt {method} ({search})", res.nit, res.nfev, _converged(res),
                         fmt_s(t), fmt_s(t / max(res.nit, 1)), f"{res.cost:.10g}",
                         (f"{t / ref.solve_s:.3g}" if res.success else
                          f"({t / ref.solve_s:.3g} at the cap)") if ref else "n/a",
                         f"{(res.cost - ref.cost) / abs(ref.cost):+.1e}" if ref else "n/a"])
        if ref:
            rows.append([name, "CasADi + Ipopt (exact Hessian)", ref.iterations, "",
                         "yes" if ref.success else ref.status, fmt_s(ref.solve_s),
                         fmt_s(ref.solve_s / max(ref.iterations, 1)), f"{ref.cost:.10g}",
                         "1", "0"])
    text = table(["problem", "solver", "iterations", "evaluations", "converged",
                  "time to solution", "per iteration", "J", "time / CasADi",
                  "(J − J_CasADi) / J_CasADi"], rows)
    return text + "\n\n" + "\n".join(notes), solved


def section_sweeps(solved: dict) -> str:
    """Section 2: one forward sweep and one forward + adjoint sweep per problem."""
    rows = []
    for name, (prep, res) in solved.items():
        layout, w = prep.layout, np.asarray(res.w, float)
        fwd = per_call(lambda: layout.cost(w))
        grad = per_call(lambda: layout.fun(w))
        steps = sum(layout.steps)
        rows.append([name, len(layout.steps), steps, prep.compiled.n, prep.compiled.m,
                     fmt_s(fwd), fmt_s(grad), f"{grad / fwd:.2f}",
                     f"{fwd / steps * 1e9:.0f} ns"])
    return table(["problem", "phases", "steps", "n", "m", "forward (J)",
                  "forward + adjoint (J, ∇J)", "ratio", "forward per step"], rows)


def _cartpole(steps: int):
    return prepare(load_problem(CARTPOLE, overrides=[f"phases[0].steps={steps}"]),
                   backend="numba")


def section_hand(preps: dict) -> str:
    """Section 3: our forward sweep against a hand-written numba RK4 cart-pole."""
    from cartpole_numba import hand_cost
    rows = []
    for steps, prep in preps.items():
        sym = prep.compiled.symbolic
        T = sym.phases[0].duration
        t = (np.arange(steps) + 0.5) * T / steps
        U = 5.0 * np.sin(2 * np.pi * t / T)
        w = prep.layout.join([U[:, None]])
        J_ours = prep.layout.cost(w)
        J_hand, _ = hand_cost(sym.parameters, U, T)
        ours = per_call(lambda: prep.layout.cost(w))
        hand = per_call(lambda: hand_cost(sym.parameters, U, T))
        rows.append([steps, fmt_s(hand), fmt_s(ours), f"{ours / hand:.2f}",
                     f"{(J_ours - J_hand) / abs(J_hand):+.1e}"])
    return table(["steps", "hand-written numba RK4", "mpdopt forward (layout.cost)",
                  "mpdopt / hand", "J relative difference"], rows)


def section_scaling(preps: dict) -> str:
    """Section 4: time and peak memory per iteration against the step count."""
    rows, per_step, per_byte = [], [], []
    for steps, prep in preps.items():
        layout = prep.layout
        w = layout.initial() + 0.1
        grad = per_call(lambda: layout.fun(w), repeat=5)
        tracemalloc.start()
        tracemalloc.reset_peak()
        layout.fun(w)
        peak_eval = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        run = solve(prep, method="lbfgs", max_iter=20, tol=0.0, gtol=0.0)
        per_it = run.timings["solve_s"] / max(run.nit, 1)
        tracemalloc.start()
        solve(prep, method="lbfgs", max_iter=20, tol=0.0, gtol=0.0)
        peak_run = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
        per_step.append(grad / steps)
        per_byte.append(peak_eval / steps)
        rows.append([steps, fmt_s(grad), f"{grad / steps * 1e9:.0f} ns", fmt_s(per_it),
                     f"{peak_eval / 2**20:.3g} MiB", f"{peak_eval / steps:.0f} B",
                     f"{peak_run / 2**20:.3g} MiB", f"{rss:.0f} MiB"])
    text = table(["steps", "cost + gradient", "per step", "L-BFGS iteration (20 it)",
                  "peak memory, one evaluation", "per step",
                  "peak memory, 20 L-BFGS iterations", "process max RSS"], rows)
    sizes = list(preps)
    return text + (f"\n\nFrom {sizes[0]} to {sizes[-1]} steps the time per step changes by "
                   f"×{per_step[-1] / per_step[0]:.2f} and the memory per step by "
                   f"×{per_byte[-1] / per_byte[0]:.2f} (1 = exactly linear growth). "
                   "Peak memory: tracemalloc (numpy arrays and Python objects); the "
                   "L-BFGS column adds the optimiser's correction pairs (memory 30).")


def section_compile(paths: list[Path]) -> str:
    """Section 5: cold and cached compile in fresh interpreters."""
    rows = []
    probe = HERE / "compile_probe.py"
    for path in paths:
        with tempfile.TemporaryDirectory(prefix="mpdopt-bench-") as tmp:
            env = dict(os.environ, MPDOPT_CACHE_DIR=str(Path(tmp) / "mpdopt"),
                       NUMBA_CACHE_DIR=str(Path(tmp) / "numba"))
            for label in ("cold (empty cache)", "cached (second process)"):
                start = time.perf_counter()
                out = subprocess.run([sys.executable, str(probe), str(path)], env=env,
                                     capture_output=True, text=True, check=True, cwd=ROOT)
                wall = time.perf_counter() - start
                r = json.loads(out.stdout.strip().splitlines()[-1])
                rows.append([path.stem, label, fmt_s(r["import_s"]), fmt_s(r["load_s"]),
                             fmt_s(r["compile_s"] - r["backend_s"] - r["kernels_s"]),
                             fmt_s(r["backend_s"]), fmt_s(r["kernels_s"]),
                             fmt_s(r["compile_s"]), fmt_s(r["first_eval_s"]), fmt_s(wall),
                             "yes" if r["cold"] else "no"])
    text = table(["problem", "run", "import mpdopt", "load file", "sympy model + codegen",
                  "numba backend (sweep)", "ddp kernels", "compile_s (total)",
                  "first evaluation", "process wall",
                  "module written"], rows)
    floor = []
    with tempfile.TemporaryDirectory(prefix="mpdopt-bench-") as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=str(Path(tmp) / "numba"))
        for _ in range(2):
            out = subprocess.run([sys.executable, str(HERE / "numba_floor.py")], env=env,
                                 capture_output=True, text=True, check=True, cwd=ROOT)
            floor.append(json.loads(out.stdout.strip().splitlines()[-1]))
    return text + (f"\n\nnumba's own floor (`bench/numba_floor.py`, fresh interpreters): "
                   f"import {fmt_s(floor[1]['import_s'])}, first call of a trivial cached "
                   f"`@njit` function {fmt_s(floor[1]['first_call_s'])} "
                   f"(compiling it: {fmt_s(floor[0]['first_call_s'])}); every process pays "
                   "numba's initialisation once, in the numba backend's column above.")


def section_batched(sizes=(1, 4, 16, 64), runs: int = 8) -> str:
    """Section 6: batched sweeps of the numpy backend, and lock-step solves."""
    from mpdopt_cli import solve_many
    prep = prepare(CARTPOLE, backend="numpy")
    fast = prepare(CARTPOLE, backend="numba")
    model, rng = prep.compiled, np.random.default_rng(0)
    T = np.array([ph.duration for ph in model.phases])
    rows = []
    one = per_call(lambda: fast.layout.fun(fast.layout.initial() + 0.1), repeat=5)
    for B in sizes:
        U = [0.5 * rng.standard_normal((B, ph.steps, model.m)) for ph in model.phases]
        TT = np.repeat(T[None], B, axis=0)
        t = per_call(lambda: prep.backend.evaluate_batch(U, TT), repeat=3, min_s=0.05)
        rows.append([B, fmt_s(t), fmt_s(t / B), f"{t / B / one:.1f}"])
    first = table(["trajectories B", "numpy forward + adjoint, B at once", "per trajectory",
                   "per trajectory / numba's one"], rows)
    lq = ROOT / "problems" / "lq-double-integrator.toml"
    values = [1.0 + 0.25 * k for k in range(runs)]
    problems = [load_problem(lq, [f"initial.x={v}", "solver.method=lbfgs"]) for v in values]

    def clock(fn):
        start = time.perf_counter()
        out = fn()
        return time.perf_counter() - start, out

    timed = {
        "numpy, one after another": clock(lambda: [solve(p, backend="numpy") for p in problems]),
        "numpy, lock-step (solve_many)": clock(lambda: solve_many(problems, backend="numpy")),
        "numba, one after another": clock(lambda: [solve(p, backend="numba") for p in problems]),
    }
    alone = timed["numpy, one after another"][1]
    ref = timed["numpy, one after another"][0]
    rows = []
    for label, (wall, results) in timed.items():
        same = all(r.cost == a.cost and r.nit == a.nit for r, a in zip(results, alone))
        worst = max(abs(r.cost - a.cost) / abs(a.cost) for r, a in zip(results, alone))
        rows.append([label, fmt_s(wall), f"{ref / wall:.1f}", sum(r.nit for r in results),
                     "yes" if same else f"no: max |ΔJ|/J {worst:.1e}"])
    second = table([f"{runs} L-BFGS solves of lq-double-integrator (initial.x swept)", "wall",
                    "speed-up", "iterations", "J and iterations = numpy alone"], rows)
    return (first + f"\n\nnumba's one forward + adjoint sweep: {fmt_s(one)}.\n\n" + second
            + "\n\nThe numpy sweep's time is its per-operation overhead, so B trajectories "
            "cost little more than one; lock-step solves share it. The compiled sweep has no "
            "such overhead and stays faster one at a time, so only the numpy backend batches "
            "(`solve_many`, `mpdopt batch --backend numpy`). Walls include each solve's "
            "preparation (model and compiled code from the cache).")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="smaller caps and sizes (a smoke run, not for results.md)")
    parser.add_argument("--out", default=str(HERE / "results.md"))
    args = parser.parse_args()
    cap = 200 if args.quick else FIRST_ORDER_CAP
    sizes = SIZES[:2] if args.quick else SIZES

    start = time.perf_counter()
    header = machine(ROOT)
    paths = [Path(p) for p in sorted(glob.glob(str(ROOT / "problems" / "*.toml")))]
    sections = []

    def emit(title: str, body: str) -> None:
        block = f"## {title}\n\n{body}\n"
        print(block, flush=True)
        sections.append(block)

    text, solved = section_solve(paths, cap)
    emit("1. Time to solution: mpdopt (sd, cg, lbfgs, ddp) and CasADi + Ipopt", text + (
        f"\n\nmpdopt: `solve_s` (the optimisation loop, compile excluded), numba backend, "
        f"the file's line search; sd and cg capped at {cap} iterations, lbfgs and ddp at "
        "the file's `max_iter` (lbfgs with its `memory`); ddp (what `auto`, the "
        "default, picks unless smoothed controls are bounded) with its own rollout "
        "search. CasADi: the `nlpsol` call "
        "only (the NLP built beforehand), multiple shooting on the same RK4 grid, exact Hessian, `tol` 1e-10. "
        "Times are medians of up to 5 solves when a solve is short."))
    emit("2. One sweep per problem (numba backend, at the L-BFGS solution)",
         section_sweeps(solved) + "\n\nMedian of 5 timeit runs of `layout.cost(w)` "
         "(forward) and `layout.fun(w)` (forward + adjoint).")
    preps = {s: _cartpole(s) for s in sizes}
    emit("3. Forward sweep against a hand-written numba RK4 (cart-pole)", section_hand(preps)
         + "\n\nu = 5 sin(2πt/T) on every grid. Both keep only the node states (mpdopt's "
         "cost-only sweep, no stage tape); mpdopt's also sums L at every stage (the hand "
         "loop knows L = ½ Qu u² is constant on a step) and is one call through the "
         "decision vector's layout.")
    emit("4. Cost of one iteration against the number of steps (cart-pole)",
         section_scaling(preps))
    two = [p for p in paths if p.stem in ("cartpole-swingup", "rover-upright")] or paths[:2]
    emit("5. Compile time, cold and cached (fresh interpreter each)", section_compile(two))
    emit("6. Batched evaluation: numpy sweeps and lock-step solves", section_batched(
        runs=4 if args.quick else 8))

    total = time.perf_counter() - start
    load = os.getloadavg()
    doc = ("# mpdopt benchmark results\n\nProduced by `make bench` (`bench/run.py`); "
           "timings only.\n\n" + "\n".join(header)
           + f"\n- load average at end: {load[0]:.2f}; whole bench {total:.0f} s\n\n"
           + "\n".join(sections))
    if not args.quick:
        Path(args.out).write_text(doc)
        print(f"written {args.out} ({total:.0f} s)")


if __name__ == "__main__":
    main()
