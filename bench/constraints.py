"""Constrained examples: mpdopt's default method beside CasADi + Ipopt (same discrete problem).

For each example with hard constraints, mpdopt solves it with the file's
settings (``method = "auto"``: ddp with the augmented-Lagrangian outer loop
where it applies), and Ipopt solves the multiple-shooting transcription of
``casadi_ref`` (the same RK4 steps, J and control bounds) with every hard
constraint of the file as an NLP constraint at the same nodes: g at node
k < N with u_k, at the last node with the last step's u, the first phase's
node 0 left out where no decision moves it (as mpdopt does).  Both
violations are measured by mpdopt's own :func:`~mpdopt_cli.constraints.augmented.measure`
on the controls each returns, so the column means the same for both.

Run: ``.venv/bin/python bench/constraints.py`` (writes bench/constraints.md).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import casadi as ca  # noqa: E402

from casadi_ref import _phase_functions, _rk4, to_casadi  # noqa: E402
from mpdopt_cli.api import prepare, solve  # noqa: E402
from mpdopt_cli.constraints import augmented  # noqa: E402
from mpdopt_cli.spec import load_problem  # noqa: E402

EXAMPLES = ["bryson-denham.toml", "cartpole-track-limit.toml", "rover-upright-hard.toml"]


def ipopt_constrained(prep, *, tol: float = 1e-10, max_iter: int = 3000, repeats: int = 3,
                      min_total_s: float = 1.0):
    """Ipopt on the multiple-shooting NLP with the file's hard constraints.

    Returns (controls per phase, J, seconds (median of the repeats), iterations, status).
    """
    model = prep.compiled.symbolic
    nodes = prep.hard.nodes
    if any(ph.optimize_duration for ph in model.phases) or model.smoothing:
        raise NotImplementedError("optimised durations or smoothing: not in this transcription")
    n, m = model.n, model.m
    params = {s: float(v) for s, v in zip(model.p, model.p_values)}
    env0 = dict(params)
    w, lbw, ubw, w0, g, lbg, ubg = [], [], [], [], [], [], []
    lo, hi = model.control_lower, model.control_upper
    J = 0
    xk = ca.DM(np.asarray(model.x0, float))
    x_sim = np.asarray(model.x0, float)
    t0 = 0.0
    U_syms, X_nodes, t_nodes = [], [], []
    for i, ph in enumerate(model.phases):
        fL, phi = _phase_functions(model, ph, env0)
        h = ph.duration / ph.steps
        xs, us, ts, hs = ca.SX.sym("x", n), ca.SX.sym("u", m), ca.SX.sym("t"), ca.SX.sym("h")
        step = ca.Function("step", [xs, us, ts, hs], list(_rk4(fL, xs, us, ts, hs)))
        Ui, Xi = [], [xk]
        for k in range(ph.steps):
            uk = ca.SX.sym(f"u_{i}_{k}", m)
            w.append(uk), lbw.append(lo), ubw.append(hi), w0.append(np.zeros(m))
            Ui.append(uk)
            x_next, dq = step(xk, uk, t0 + k * h, h)
            J = J + dq
            x_sim = np.array(step(x_sim, np.zeros(m), t0 + k * h, h)[0]).ravel()
            xk = ca.SX.sym(f"x_{i}_{k + 1}", n)
            w.append(xk), lbw.append(np.full(n, -np.inf)), ubw.append(np.full(n, np.inf))
            w0.append(x_sim if np.isfinite(x_sim).all() else np.asarray(model.x0, float))
            g.append(x_next - xk), lbg.append(np.zeros(n)), ubg.append(np.zeros(n))
            Xi.append(xk)
        t_nodes.append(t0 + h * np.arange(ph.steps + 1))
        t0 += ph.duration
        J = J + phi(xk, Ui[-1], t0)  # the hard points' ½fᵀQf are not in it
        U_syms.append(Ui)
        X_nodes.append(Xi)
    J = J + model.time_weight * sum(ph.duration for ph in model.phases)
    # the hard constraints at their nodes
    x, u, t = ca.SX.sym("x", n), ca.SX.sym("u", m), ca.SX.sym("t")
    for c_index, c in enumerate(nodes.constraints):
        env = dict(env0)
        env.update({s: x[j] for j, s in enumerate(model.x)})
        env.update({s: u[j] for j, s in enumerate(model.u)})
        env[model.t] = t
        gf = ca.Function("g", [x, u, t], [ca.SX(to_casadi(c.expr, env, {}))])
        N = model.phases[c.phase].steps
        for k in nodes.nodes(c_index)[nodes.counted(c_index)]:
            g.append(gf(X_nodes[c.phase][k], U_syms[c.phase][min(k, N - 1)],
                        t_nodes[c.phase][k]))
            lbg.append([c.lower]), ubg.append([c.upper])
    nlp = {"x": ca.vertcat(*w), "f": J, "g": ca.vertcat(*g)}
    solver = ca.nlpsol("ipopt", "ipopt", nlp, {"ipopt.print_level": 0, "print_time": False,
                                               "ipopt.sb": "yes", "ipopt.tol": tol,
                                               "ipopt.max_iter": max_iter})
    cat = [np.concatenate([np.atleast_1d(np.asarray(v, float)) for v in a])
           for a in (w0, lbw, ubw, lbg, ubg)]
    args = dict(x0=cat[0], lbx=cat[1], ubx=cat[2], lbg=cat[3], ubg=cat[4])
    times = []
    while not times or (len(times) < repeats and sum(times) < min_total_s):
        start = time.perf_counter()
        sol = solver(**args)
        times.append(time.perf_counter() - start)
    stats = solver.stats()
    get = ca.Function("get", [nlp["x"]], [ca.vertcat(*[ca.vertcat(*Ui) for Ui in U_syms])])
    flat = np.array(get(np.array(sol["x"]).ravel())).ravel()
    controls, start = [], 0
    for ph in model.phases:
        controls.append(flat[start:start + ph.steps * m].reshape(ph.steps, m))
        start += ph.steps * m
    return (controls, float(sol["f"]), float(np.median(times)),
            int(stats.get("iter_count", -1)), str(stats.get("return_status", "")))


def main() -> None:
    rows, notes = [], []
    for name in EXAMPLES:
        path = HERE.parent / "problems" / name
        prep = prepare(load_problem(path), backend="numba")
        runs = [solve(prep) for _ in range(2)]  # the second: nothing left to compile
        res = runs[-1]
        t_mp = res.timings["solve_s"]
        controls, J_ip, t_ip, it_ip, status = ipopt_constrained(prep)
        w_ip = prep.layout.join(controls, prep.layout.durations0)
        at_ip = augmented.measure(prep.layout, prep.hard.nodes, w_ip)
        viol_ip = float(np.max(at_ip.violation, initial=0.0))
        rows.append([path.stem, f"mpdopt {res.method} (auto)", f"{res.cost:.10g}",
                     f"{res.constraint_violation:.1e}",
                     f"{res.nit} ({res.outer_iterations} outer)", f"{t_mp:.3g} s",
                     f"{t_mp / t_ip:.3g}"])
        rows.append([path.stem, "CasADi + Ipopt (exact Hessian)", f"{J_ip:.10g}",
                     f"{viol_ip:.1e}", str(it_ip), f"{t_ip:.3g} s", "1"])
        notes.append(f"- `{path.stem}`: (J_mpdopt − J_Ipopt)/|J_Ipopt| = "
                     f"{(res.cost - J_ip) / abs(J_ip):+.1e}; mpdopt's J at Ipopt's controls "
                     f"{at_ip.cost:.10g} (the same discrete problem); Ipopt: {status}; "
                     f"mpdopt: {res.message}")
        print(rows[-2], rows[-1], sep="\n", flush=True)
    head = ["problem", "solver", "J", "max violation", "iterations", "time to solution",
            "time / Ipopt"]
    lines = ["# Constrained examples: mpdopt's default method and CasADi + Ipopt", "",
             "Made by `bench/constraints.py` (one run; times: mpdopt's second solve after "
             "prepare, nothing compiled in it; Ipopt's median of up to 3 solves from its "
             "u = 0 simulation). Violations measured by mpdopt on each solver's controls.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    lines += [""] + notes + [""]
    (HERE / "constraints.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
