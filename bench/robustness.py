"""Robustness study: the methods on randomised variants of every example.

``.venv/bin/python bench/robustness.py [--variants N] [--seed S] [NAME ...]``
(every ``problems/*.toml`` without names) writes ``bench/robustness.md``.

Each example is solved in ``N`` variants (default 20): every numeric
physical parameter of its ``[parameters]`` table (a literal; derived
expressions follow from them) multiplied by a factor drawn log-uniform in
[1/3, 3], and every point-constraint weight ``Q`` set to a value drawn
log-uniform in [1e3, 1e7] (a weight list or matrix scaled so that its
largest entry is the drawn value; written as a parameter s multiplying the
residuals, ½ (s f)ᵀ Q (s f), so that all variants of an example share one
compiled model: a weight is a literal of the generated code).  The draws are seeded per example and
variant, so a variant does not change when examples are added.  Each
variant is solved from the same start (u = 0, durations as written) with the
file's settings by

* ``auto``: the default method (what ``mpdopt solve`` runs),
* ``ddp`` and ``lbfgs`` by name,
* ``ipopt``: CasADi + Ipopt on the same discrete problem
  (``casadi_ref.solve_casadi``; multiple shooting from u = 0 with the node
  states of the u = 0 simulation), its J taken as mpdopt's J at Ipopt's
  controls, so that all methods are compared on one function.

A method *reaches the best J* of a variant when its J is at most
``J_best + 1e-6 max(|J_best|, 1)``, ``J_best`` the least J any method found.
The table gives per example and method the share of variants that reach it,
and how often and by how much the default ends above L-BFGS.
"""

from __future__ import annotations

import argparse
import copy
import glob
import json
import sys
import time
import zlib
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

from timing import machine, table  # noqa: E402

from mpdopt_cli import prepare, solve  # noqa: E402
from mpdopt_cli.api import evaluate_controls  # noqa: E402
from mpdopt_cli.ddp.method import applicable  # noqa: E402
from mpdopt_cli.spec.load import problem_from_dict, read_file  # noqa: E402

#: Relative tolerance of "reaches the best J".
RTOL = 1e-6
#: Physical parameters: multiplied by 3**U(-1, 1).
PARAM_FACTOR = 3.0
#: Point weights: 10**U(3, 7).
WEIGHT_DECADES = (3.0, 7.0)
METHODS = ("auto", "ddp", "lbfgs", "ipopt")
#: Parameter names of the weights' square roots (see :func:`variant`).
WEIGHT_PREFIX = "robustness_weight_"


def variant(data: dict, name: str, index: int, seed: int) -> tuple[dict, dict]:
    """One randomised copy of a problem file's data.

    Returns
    -------
    (dict, dict)
        The changed data and what was drawn (parameter -> value, ``Q[i]`` ->
        weight of phase i's point constraint).
    """
    rng = np.random.default_rng([seed, zlib.crc32(name.encode()), index])
    data = copy.deepcopy(data)
    drawn = {}
    for key, value in list((data.get("parameters") or {}).items()):
        if isinstance(value, (int, float)) and not isinstance(value, bool) and value != 0:
            data["parameters"][key] = float(value) * PARAM_FACTOR ** rng.uniform(-1.0, 1.0)
            drawn[key] = data["parameters"][key]
    for i, phase in enumerate(data.get("phases") or []):
        point = phase.get("point_constraint")
        if not point or "Q" not in point:
            continue
        weight = 10.0 ** rng.uniform(*WEIGHT_DECADES)
        Q = np.asarray(point["Q"], float)
        top = float(np.max(np.abs(Q))) if Q.size else 0.0
        if top > 0:
            # ½ (s f)ᵀ Q (s f) = ½ fᵀ (s² Q) f: the weight enters as a parameter s
            # of the residuals, so that all variants share one compiled model
            # (a weight is a literal of the generated code, a parameter is not).
            name_s = f"{WEIGHT_PREFIX}{i}"
            data.setdefault("parameters", {})[name_s] = float(np.sqrt(weight / top))
            point["f"] = [f"{name_s}*({expr})" for expr in point["f"]]
        drawn[f"Q[{i}]"] = weight
    return data, drawn


def _solve_ipopt(prep):
    from casadi_ref import solve_casadi

    ref = solve_casadi(prep.compiled.symbolic)
    ev = evaluate_controls(prep, ref.controls, ref.durations)
    return float(ev.cost), ref.iterations, ref.solve_s, ref.success


def run_variant(path: Path, data: dict, methods: tuple[str, ...]) -> dict:
    """Solve one variant by each method; J, iterations and seconds per method."""
    prep = prepare(problem_from_dict(data, file=path), backend="numba")
    # a start whose rollout is not finite: no single-shooting method can begin
    out = {"start_finite": bool(np.isfinite(prep.layout.cost(prep.layout.initial())))}
    for method in methods:
        if method == "ddp" and applicable(prep.layout) is not None:
            continue
        start = time.perf_counter()
        cause = None
        try:
            if method == "ipopt":
                J, nit, solve_s, ok = _solve_ipopt(prep)
            else:
                res = solve(prep, method=None if method == "auto" else method)
                J, nit, solve_s, ok = res.cost, res.nit, res.timings["solve_s"], res.success
                cause = res.cause
                if method == "auto":
                    out["auto_method"] = res.method
        except Exception as err:  # one failure is a result of the study, not its end
            J, nit, solve_s, ok = float("nan"), 0, time.perf_counter() - start, False
            print(f"    {method}: {type(err).__name__}: {err}", flush=True)
        out[method] = dict(J=float(J) if np.isfinite(J) else float("inf"), nit=int(nit),
                           solve_s=float(solve_s), success=bool(ok), cause=cause,
                           wall_s=time.perf_counter() - start)
    return out


def reached(J: float, best: float) -> bool:
    """J within RTOL of the best J found (relative, and absolute below |J| = 1)."""
    return bool(np.isfinite(J) and J <= best + RTOL * max(abs(best), 1.0))


def study(paths: list[Path], n: int, seed: int, methods: tuple[str, ...],
          json_path: str | None = None) -> list[dict]:
    """Every variant of every example; the records so far rewritten to ``json_path``
    after each variant, so that a run cut short keeps what it solved."""
    records = []
    for path in paths:
        data = read_file(path)
        for k in range(n):
            changed, drawn = variant(data, path.stem, k, seed)
            start = time.perf_counter()
            out = run_variant(path, changed, methods)
            Js = {m: out[m]["J"] for m in methods if m in out}
            best = min(Js.values())
            rec = dict(example=path.stem, variant=k, seed=seed, drawn=drawn, results=out,
                       best=best,
                       reached={m: reached(J, best) for m, J in Js.items()},
                       start_finite=out.pop("start_finite"))
            records.append(rec)
            print(f"{path.stem:28s} {k:3d} " + " ".join(
                f"{m} {J:.9g}{'' if rec['reached'][m] else '*'} ({out[m]['nit']} it, "
                f"{out[m]['wall_s']:.1f} s)" for m, J in Js.items())
                + f"  ({time.perf_counter() - start:.1f} s)", flush=True)
            if json_path:
                Path(json_path).write_text(json.dumps(records))
    return records


def _gap(rec: dict) -> float:
    """The default's J above L-BFGS's, relative (<= 0: not above)."""
    a, b = rec["results"].get("auto"), rec["results"].get("lbfgs")
    if a is None or b is None:
        return float("nan")
    if not np.isfinite(b["J"]):
        return -np.inf
    return (a["J"] - b["J"]) / max(abs(b["J"]), 1.0)


def _why(rec: dict) -> str:
    """Why the default missed the best J of a variant."""
    if not np.isfinite(rec["best"]):
        return "no method found a finite J"
    if not rec.get("start_finite", True):
        return "start not finite"
    auto = rec["results"]["auto"]
    if not auto["success"]:
        return f"not converged ({auto.get('cause') or 'failed'})"
    return "another local minimum"


def _generated_by(records: list[dict], args) -> str:
    """The command lines that produced the records (one per merged run)."""
    cmd = ".venv/bin/python bench/robustness.py"
    if not args.merge:
        return (f"Generated by `{cmd} --variants {args.variants} --seed {args.seed}"
                + (f" {' '.join(args.names)}" if args.names else "") + "`.")
    runs = []
    for f in args.merge:
        recs = json.loads(Path(f).read_text())
        names = list(dict.fromkeys(r["example"] for r in recs))
        counts = sorted({sum(r["example"] == n for r in recs) for n in names})
        seeds = sorted({str(r.get("seed", "?")) for r in recs})
        runs.append(f"`{cmd} --variants {','.join(map(str, counts))} --seed {','.join(seeds)} "
                    f"--json {Path(f).name} {' '.join(names)}`")
    return ("Generated by " + " and ".join(runs) + (" (run side by side)" if len(runs) > 1
                                                      else "")
            + f", merged by `{cmd} --merge {' '.join(Path(f).name for f in args.merge)}`.")


def _share(got: list[bool]) -> str:
    """``k/n (p %)``, p rounded down so that a share under a target never reads as it."""
    if not got:
        return "n/a"
    return f"{sum(got)}/{len(got)} ({np.floor(1000 * sum(got) / len(got)) / 10:g} %)"


def report(records: list[dict], methods: tuple[str, ...], args) -> str:
    names = list(dict.fromkeys(r["example"] for r in records))
    header = ["example", "variants", "no finite J", "start not finite"] + \
        [f"{m} reaches best" for m in methods] + \
        ["auto reaches best, finite start", "auto > lbfgs + 1e-6", "worst auto vs lbfgs", "median solve auto / lbfgs (s)"]
    rows = []

    def row(label, recs):
        # the shares count the variants where some method found a finite J
        cells = [label, len(recs), sum(not np.isfinite(r["best"]) for r in recs),
                 sum(not r.get("start_finite", True) for r in recs)]
        recs = [r for r in recs if np.isfinite(r["best"])]
        for m in methods:
            got = [r["reached"][m] for r in recs if m in r["reached"]]
            cells.append(_share(got))
        # where a single-shooting method can begin at all
        cells.append(_share([r["reached"]["auto"] for r in recs
                             if r.get("start_finite", True) and "auto" in r["reached"]]))
        gaps = np.array([_gap(r) for r in recs])
        gaps = gaps[np.isfinite(gaps)]
        cells.append(int(np.sum(gaps > RTOL)) if gaps.size else "n/a")
        cells.append(f"{gaps.max():+.1e}" if gaps.size else "n/a")
        ta = [r["results"]["auto"]["solve_s"] for r in recs if "auto" in r["results"]]
        tl = [r["results"]["lbfgs"]["solve_s"] for r in recs if "lbfgs" in r["results"]]
        cells.append(f"{np.median(ta):.3f} / {np.median(tl):.3f}" if ta and tl else "n/a")
        return cells

    for name in names:
        rows.append(row(f"`{name}`", [r for r in records if r["example"] == name]))
    rows.append(row("**all**", records))
    misses = [r for r in records if "auto" in r["reached"] and not r["reached"]["auto"]]
    misses.sort(key=lambda r: np.isfinite(r["best"]))
    lines = [
        "# Robustness study",
        "",
        _generated_by(records, args),
        "Each example with its numeric parameters multiplied by 3^U(-1,1) and each point "
        "weight set to 10^U(3,7); every method from u = 0 with the file's settings; "
        f"\"reaches best\": J ≤ J_best + {RTOL:g}·max(|J_best|, 1) with J_best the least J of "
        "any method. `auto` is the default method; `ipopt` is CasADi + Ipopt on the same "
        "discrete problem, its J evaluated by mpdopt at Ipopt's controls. \"no finite J\": "
        "variants where no method found a finite J (left out of the shares); \"start not "
        "finite\": variants whose rollout from the start is not finite, where mpdopt's "
        "methods (single shooting) cannot begin.",
        "",
        *machine(ROOT),
        "",
        table(header, rows),
        "",
        "The default (`auto`, ddp with penalty continuation, `mpdopt_cli/api.py`) follows "
        "the file's continuation path and a second one (1e-2, 1e-1); where the two end more "
        "than 1e-6 apart (two basins), a third, gentler one (1e-5, 1e-3, 1e-1); where the "
        "least J so far ends at the iteration limit, the problem as written (no "
        "continuation); it keeps the least J. All stages of a path stop by one scale, the "
        "least start gradient of its stages (`optimize/base.py`, `one_scale`). \"auto "
        "reaches best, finite start\": the share among the variants whose start is finite. "
        "Shares are rounded down.",
        "",
    ]
    if misses:
        lines += ["Variants where the default does not reach the best J:", ""]
        lines.append(table(["example", "variant", "why", "drawn"] + [f"J {m}" for m in methods],
                           [[f"`{r['example']}`", r["variant"], _why(r),
                             ", ".join(f"{k}={v:.3g}" for k, v in r["drawn"].items())]
                            + [f"{r['results'][m]['J']:.9g}" if m in r["results"] else "n/a"
                               for m in methods] for r in misses]))
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help="example names (problems/NAME.toml); all without")
    parser.add_argument("--variants", type=int, default=20, help="variants per example")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--methods", default=",".join(METHODS),
                        help="comma-separated subset of " + ", ".join(METHODS))
    parser.add_argument("--out", default=str(HERE / "robustness.md"),
                        help="markdown file to write ('-': print only)")
    parser.add_argument("--json", help="also write the records to this JSON file")
    parser.add_argument("--merge", nargs="+", metavar="JSON",
                        help="no solves: the report of records written by earlier --json runs")
    args = parser.parse_args(argv)
    methods = tuple(m for m in args.methods.split(",") if m)
    unknown = set(methods) - set(METHODS)
    if unknown or "auto" not in methods:
        parser.error(f"--methods must include auto and be among {', '.join(METHODS)}")
    if "ipopt" in methods:
        try:
            import casadi  # noqa: F401
        except ImportError:
            print("casadi is not installed (`.venv/bin/pip install casadi`): no ipopt column",
                  file=sys.stderr)
            methods = tuple(m for m in methods if m != "ipopt")
    if args.merge:
        records = [r for f in args.merge for r in json.loads(Path(f).read_text())]
        args.names = list(dict.fromkeys(r["example"] for r in records))
        args.variants = ",".join(str(v) for v in sorted({sum(r["example"] == n for r in records)
                                                          for n in args.names}))
    else:
        paths = ([ROOT / "problems" / f"{n}.toml" for n in args.names] if args.names else
                 [Path(p) for p in sorted(glob.glob(str(ROOT / "problems" / "*.toml")))])
        records = study(paths, args.variants, args.seed, methods, args.json)
    text = report(records, methods, args)
    print(text)
    if args.out != "-":
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
