"""Closed-loop MPC: mpdopt's loop against the same loop closed by CasADi + Ipopt.

Both controllers run against the same plant: mpdopt's own
:class:`mpdopt_cli.mpc.plant.Plant` (the file's ``[mpc.plant]``: mismatched
parameters, disturbance, DOP853 on every held control), driven here through
the same ``_Sim`` record the loop of ``run_mpc`` uses, with the same noise
(drawn from the same seeded generator in the same order: process noise, then
one measurement per step node) and the same schedule (``schedule``: samples,
steps per sample, shrinking horizon).  Ipopt's loop applies each plan's
controls over the sample, open loop between samples (it has no feedback
gains); mpdopt's applies what ``[mpc]`` says (by default, ddp's gains).

The default problem is ``problems/cartpole-swingup.toml`` with the ``[mpc]``
tables of ``DEFAULT_SET`` (``--set`` overrides: a shrinking 2 s horizon
re-planned every 40 ms, 10 warm-started iterations per sample, ddp's gains,
a 20 % heavier pole, a push near t = 0.6 s, process and sensor noise).  The
loop written here needs the shrinking mode; problems/cartpole-mpc.toml is
receding.

Ipopt's controller: at every sample the multiple-shooting NLP of the
remaining steps (one NLP per remaining horizon length, built before the loop,
the measured state and the start time as parameters), the RK4 map and exact
Hessian of ``casadi_ref`` (the same discrete problem mpdopt minimises),
warm-started from the previous solution shifted by one sample: primal
variables and multipliers (``warm_start_init_point``).  The first plan is
solved cold, as mpdopt's is, and is not one of the per-sample times.

Run: ``.venv/bin/python bench/mpc.py [PROBLEM] [--set KEY=VALUE ...]`` from
the repository root; writes bench/mpc.md (``--out``).  Without PROBLEM, the
default file and ``DEFAULT_SET`` (then any ``--set``); with PROBLEM, that file
and the ``--set`` given only.  ``--repeats 1`` is the shortest run.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

import casadi as ca  # noqa: E402

from casadi_ref import _phase_functions, _rk4  # noqa: E402
from mpdopt_cli import load_problem, prepare  # noqa: E402
from mpdopt_cli.mpc import run_mpc  # noqa: E402
from mpdopt_cli.mpc.loop import _Sim, schedule  # noqa: E402
from mpdopt_cli.mpc.plant import Plant  # noqa: E402
from mpdopt_cli.spec.mpc import check_mpc  # noqa: E402
from timing import fmt_s, machine, table, write_keeping_section  # noqa: E402

DEFAULT = ROOT / "problems" / "cartpole-swingup.toml"
# The closed loop this bench measures, written as ``--set`` overrides of
# DEFAULT (which has no [mpc] table; the overrides create it): the shrinking
# loop the Ipopt controller below is written for.
DEFAULT_SET = (
    "mpc.sample_time=0.04",                 # 2 steps of the 100-step grid
    'mpc.mode="shrinking"',                 # the end time stays at 2 s
    "mpc.max_iter=10",                      # per sample, warm-started
    "mpc.feedback=true",                    # ddp's gains between the samples' updates
    "mpc.plant.parameters={ m2 = 0.36 }",   # the pole is 20 % heavier than modelled
    'mpc.plant.disturbance={ dq1 = "2*exp(-((t - 0.6)/0.05)**2)" }',  # a push near t = 0.6 s
    "mpc.plant.process_noise={ dq2 = 0.05 }",
    "mpc.plant.measurement_noise={ q1 = 0.002, q2 = 0.002 }",
    'mpc.plant.integrator="dop853"',
    "mpc.plant.seed=0",
)


class IpoptController:
    """Shrinking-horizon multiple shooting of a one-phase problem, one NLP per length.

    Parameters
    ----------
    model : SymbolicModel
        The controller's model (the file's parameters, not the plant's).
    tol, max_iter : float, int
        Ipopt's options at every sample.
    first_max_iter : int
        The cap of the first plan (the whole horizon, solved cold before the
        plant starts, as mpdopt's first plan with ``[solver] max_iter``).
    """

    def __init__(self, model, *, tol: float = 1e-8, max_iter: int = 3000,
                 first_max_iter: int = 3000) -> None:
        if len(model.phases) != 1:
            raise ValueError("the Ipopt loop handles one-phase problems")
        self.model = model
        self.n, self.m = model.n, model.m
        ph = model.phases[0]
        self.N = ph.steps
        self.h = ph.duration / ph.steps
        self.T = ph.duration
        params = {s: float(v) for s, v in zip(model.p, model.p_values)}
        self.fL, self.phi = _phase_functions(model, ph, params)
        xs, us, ts = ca.SX.sym("x", self.n), ca.SX.sym("u", self.m), ca.SX.sym("t")
        self.step = ca.Function("step", [xs, us, ts], list(_rk4(self.fL, xs, us, ts, self.h)))
        self.opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                     "ipopt.tol": tol, "ipopt.max_iter": max_iter}
        self.first_max_iter = first_max_iter
        self.lo = np.asarray(model.control_lower, float)
        self.hi = np.asarray(model.control_upper, float)
        self.solvers: dict[int, object] = {}
        self.build_s = 0.0

    def solver(self, N: int):
        """The NLP of the last N steps: w = [u_0, x_1, ..., u_{N-1}, x_N], p = [x0, t0]."""
        if N in self.solvers:
            return self.solvers[N]
        tic = time.perf_counter()
        n, m = self.n, self.m
        P = ca.SX.sym("p", n + 1)
        xk, t0 = P[:n], P[n]
        w, g, J = [], [], 0
        uk = None
        for k in range(N):
            uk = ca.SX.sym(f"u{k}", m)
            x_next, dq = self.step(xk, uk, t0 + k * self.h)
            J = J + dq
            xk = ca.SX.sym(f"x{k + 1}", n)
            w += [uk, xk]
            g.append(x_next - xk)
        J = J + self.phi(xk, uk, t0 + N * self.h) + self.model.time_weight * self.T
        nlp = {"x": ca.vertcat(*w), "p": P, "f": J, "g": ca.vertcat(*g)}
        opts = dict(self.opts)
        if N == self.N:
            opts["ipopt.max_iter"] = self.first_max_iter
        s = ca.nlpsol(f"ipopt{N}", "ipopt", nlp, opts)
        self.solvers[N] = s
        self.build_s += time.perf_counter() - tic
        return s

    def bounds(self, N: int):
        block_lo = np.concatenate([self.lo, np.full(self.n, -np.inf)])
        block_hi = np.concatenate([self.hi, np.full(self.n, np.inf)])
        return np.tile(block_lo, N), np.tile(block_hi, N)

    def cold_start(self, x0: np.ndarray, t0: float, N: int) -> np.ndarray:
        """u = 0 and the RK4 simulation of it (as casadi_ref starts)."""
        w, x = [], np.asarray(x0, float)
        for k in range(N):
            x = np.array(self.step(x, np.zeros(self.m), t0 + k * self.h)[0]).ravel()
            w += [np.zeros(self.m), x]
        return np.concatenate(w)

    def solve(self, y: np.ndarray, t0: float, N: int, warm: dict | None):
        """One sample's solve: (plan controls (N, m), solution dict, seconds, stats)."""
        s = self.solver(N)
        lbx, ubx = self.bounds(N)
        args = dict(p=np.append(y, t0), lbx=lbx, ubx=ubx, lbg=np.zeros(N * self.n),
                    ubg=np.zeros(N * self.n))
        if warm is None:
            args["x0"] = self.cold_start(y, t0, N)
        else:
            args.update(x0=warm["x"], lam_x0=warm["lam_x"], lam_g0=warm["lam_g"])
        tic = time.perf_counter()
        sol = s(**args)
        dt = time.perf_counter() - tic
        stats = s.stats()
        out = {k: np.array(sol[k]).ravel() for k in ("x", "lam_x", "lam_g")}
        U = out["x"].reshape(N, self.m + self.n)[:, :self.m]
        return U, out, dt, stats

    def shifted(self, sol: dict, k: int) -> dict:
        """The solution without its first k steps (the shrinking horizon drops them)."""
        b = self.m + self.n
        return {"x": sol["x"][k * b:], "lam_x": sol["lam_x"][k * b:],
                "lam_g": sol["lam_g"][k * self.n:]}


def ipopt_loop(problem, prep, ctrl: IpoptController, *, seed: int | None = None) -> dict:
    """The loop of ``run_mpc`` (shrinking mode) with Ipopt as the controller."""
    mpc = check_mpc(problem)
    if mpc.mode != "shrinking":
        raise ValueError("the Ipopt loop is written for the shrinking mode")
    plan_grid = schedule(problem)
    plant = Plant(prep, problem)
    sym = prep.compiled.symbolic
    nu = plant.n_user
    Ts, S = mpc.sample_time, len(plan_grid)
    total_steps = sum(n for _, _, n, _ in plan_grid)
    seed = mpc.plant.seed if seed is None else int(seed)
    # the same draws, in the same order, as run_mpc
    sigma_p = np.array([mpc.plant.process_noise.get(s, 0.0) for s in sym.state_names])
    sigma_m = np.array([mpc.plant.measurement_noise.get(s, 0.0) for s in sym.state_names])
    rng = np.random.default_rng(seed)
    process = rng.standard_normal((S, nu)) * (sigma_p * math.sqrt(Ts))
    measure = rng.standard_normal((total_steps + 1, nu)) * sigma_m
    sim = _Sim(plant, sym.smoothing)
    times, iters, ok = [], [], []
    sol, g = None, 0
    for s, (j, k, n_s, h) in enumerate(plan_grid):
        t_s = s * Ts
        y = sim.x.copy()
        y[:nu] += measure[g]
        N = ctrl.N - k
        warm = None if sol is None else ctrl.shifted(sol, prev_n)
        U, sol, dt, stats = ctrl.solve(y, t_s, N, warm)
        times.append(dt)
        iters.append(int(stats.get("iter_count", -1)))
        ok.append(bool(stats.get("success", False)))
        for i in range(n_s):
            sim.step(U[i], t_s + i * h, h, j)
        g += n_s
        sim.disturb(process[s])
        if s == S - 1:
            sim.end_phase((s + 1) * Ts, j)
        prev_n = n_s
    times = np.array(times)
    return {"cost": float(sim.cost()), "solve_s": times, "iterations": np.array(iters),
            "success": np.array(ok), "residual": sim.residuals.get(0)}


def _stats(s: np.ndarray) -> dict:
    return {"median": float(np.median(s)), "p95": float(np.percentile(s, 95)),
            "max": float(s.max())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("problem", nargs="?", default=None,
                        help="a one-phase problem file with a shrinking [mpc] "
                             "(default: cartpole-swingup.toml with DEFAULT_SET)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="override a value of the problem "
                        "(after DEFAULT_SET when PROBLEM is left out); repeatable")
    parser.add_argument("--repeats", type=int, default=3,
                        help="loops per controller; the per-sample times are medians over them")
    parser.add_argument("--out", default=str(HERE / "mpc.md"))
    args = parser.parse_args()
    path = DEFAULT if args.problem is None else Path(args.problem)
    sets = (list(DEFAULT_SET) if args.problem is None else []) + list(args.overrides)
    problem = load_problem(path, overrides=sets)
    mpc = check_mpc(problem)
    if mpc.mode != "shrinking":  # before any compile: the Ipopt loop needs it
        parser.error(f"{path}: [mpc] mode is '{mpc.mode}'; the Ipopt loop is written "
                     "for the shrinking mode (--set mpc.mode=shrinking)")
    Ts = mpc.sample_time
    prep = prepare(problem, backend="numba")
    run_mpc(problem, prep=prep, replay=False)  # warm-up: the controller's kernels compiled

    def mp_loop(prob):
        runs = [run_mpc(prob, prep=prep) for _ in range(args.repeats)]
        r = runs[-1]
        return {"result": r, "solve_s": np.median([q.sample_solve_s for q in runs], axis=0),
                "cost": r.closed_loop_cost, "iterations": r.iterations[1:],
                "residual": next((e["closed_loop"] for e in r.final_residuals), None)}

    mp_rows = {f"feedback {'on' if mpc.feedback else 'off'} (the problem)": mp_loop(problem)}
    if mpc.feedback:  # the loop Ipopt closes: the plan's controls only
        mp_rows["feedback off"] = mp_loop(load_problem(path, overrides=sets + ["mpc.feedback=false"]))
    mp = mp_rows[next(iter(mp_rows))]["result"]
    mp_open = next((e["open_loop"] for e in mp.final_residuals), None)

    model = prep.compiled.symbolic
    rows_ip = {}
    for label, cap in (("converged (tol 1e-8)", 3000),
                       (f"capped at {mpc.max_iter} iterations", mpc.max_iter)):
        ctrl = IpoptController(model, max_iter=cap)
        for _j, k, _n, _h in schedule(problem):  # every horizon built before the loop
            ctrl.solver(ctrl.N - k)
        runs = [ipopt_loop(problem, prep, ctrl) for _ in range(args.repeats)]
        r = runs[-1]
        r["solve_s"] = np.median([q["solve_s"] for q in runs], axis=0)[1:]
        r["iterations"] = r["iterations"][1:]
        r["build_s"] = ctrl.build_s
        r["first_s"] = runs[-1]["solve_s"][0]
        rows_ip[label] = r

    ref = rows_ip["converged (tol 1e-8)"]
    ref_med = float(np.median(ref["solve_s"]))
    rows, notes = [], []
    entries = [(f"mpdopt {mp.method}, max_iter {mpc.max_iter}, {k}", v) for k, v in mp_rows.items()]
    entries += [(f"CasADi + Ipopt, {k}", v) for k, v in rows_ip.items()]
    for label, r in entries:
        st = _stats(r["solve_s"])
        rows.append([label, fmt_s(st["median"]), fmt_s(st["p95"]), fmt_s(st["max"]),
                     f"{st['median'] / Ts:.3f}", f"{np.median(r['iterations']):.0f}",
                     fmt_s(st["median"] / max(np.median(r["iterations"]), 1)),
                     f"{r['cost']:.6g}",
                     f"{r['residual']:.3g}" if r["residual"] is not None else "n/a",
                     f"{st['median'] / ref_med:.3f}",
                     f"{(r['cost'] - ref['cost']) / abs(ref['cost']):+.2%}"])
    for label, r in rows_ip.items():
        notes.append(f"- Ipopt, {label}: {int((~r['success'][1:]).sum())} of "
                     f"{len(r['success']) - 1} samples stopped short of Ipopt's tol; "
                     f"first plan (cold) {fmt_s(r['first_s'])}; building the "
                     f"{len(schedule(problem))} NLPs took {fmt_s(r['build_s'])} (outside the loop)")
    text = table(["controller", "median solve / sample", "p95", "max",
                  "real-time factor (median / Ts)", "iterations / sample (median)",
                  "per iteration", "closed-loop J", "final \\|f\\|",
                  "median / Ipopt's (converged)", "(J − J_Ipopt) / J_Ipopt"], rows)
    cmd = "`.venv/bin/python bench/mpc.py" + "".join(
        [f" {args.problem}" if args.problem is not None else ""]
        + [f" --set '{o}'" for o in args.overrides]) + "`"
    if args.problem is None:
        setup = ("Problem `cartpole-swingup.toml` with the `[mpc]` tables of "
                 "`DEFAULT_SET` in `bench/mpc.py` (`--set` overrides: " +
                 ", ".join(f"`{o}`" for o in DEFAULT_SET) + ")")
    else:
        setup = f"Problem `{path.name}`"
    doc = ("# Closed-loop MPC: mpdopt against CasADi + Ipopt\n\n"
           f"Produced by {cmd} (`bench/mpc.py`, its docstring says how "
           "the two loops are made the same).\n\n" + "\n".join(machine(ROOT)) + "\n\n"
           f"{setup}: {len(mp.solve_s)} samples, Ts = {Ts:g} s, "
           f"{mpc.mode} horizon, the plant of `[mpc.plant]` (seed {mp.seed}). Times are the "
           "per-sample solve only (the first plan, solved cold before the plant starts, "
           f"excluded), medians over {args.repeats} loops per sample. mpdopt: numba backend, "
           f"first plan {fmt_s(mp.first_solve_s)}; its open-loop replay J = "
           f"{mp.open_loop_cost:.6g}, \\|f\\| = "
           f"{mp_open:.3g}.\n\n" + text + "\n\n" + "\n".join(notes) + "\n")
    print(doc)
    write_keeping_section(Path(args.out), doc, "Reading")


if __name__ == "__main__":
    main()
