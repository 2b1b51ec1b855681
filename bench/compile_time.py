"""Per-function numba compile times of a cold solve: ``python bench/compile_time.py [PROBLEM ...]``.

Each problem (default: the cart-pole swing-up and the smooth rover) is solved
in a fresh interpreter with an empty, temporary ``MPDOPT_CACHE_DIR``, as the
command line does (``mpdopt solve FILE``, the file's backend and method), with
a listener on numba's ``numba:compile`` events.  Printed per problem: every
function compiled, with its signature, its own compile time (CPU seconds of the
process, so that other work on a shared machine does not count; the nested
compiles of its callees subtracted) and the inclusive time, then the totals:
the process's CPU seconds, the seconds inside numba compiles, the number of
compiles, and J and the iterations of the solve (so a change that moves the
numbers shows at once).

``--backend numpy`` solves with the reference backend (then only the ddp
method's stagewise module compiles); ``--json FILE`` also writes the totals.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = ["problems/cartpole-swingup.toml", "problems/rover-upright-smooth.toml"]


def _short(module: str) -> str:
    """``gen``, ``ddp`` for the generated modules (named by a hash), else the name."""
    return module.split("_")[1] if module.startswith("mpdopt_") else module


def _child(path: str, backend: str | None) -> None:
    """Solve ``path`` here, timing every numba compile; one JSON line on stdout."""
    cpu0 = time.process_time()
    from numba.core import event

    stack: list[list] = []
    records: list[dict] = []

    class Listener(event.Listener):
        def on_start(self, ev):
            stack.append([time.process_time(), 0.0])

        def on_end(self, ev):
            start, nested = stack.pop()
            total = time.process_time() - start
            if stack:
                stack[-1][1] += total
            disp = ev.data["dispatcher"]
            sig = ", ".join(str(a) for a in ev.data["args"])
            records.append({"name": disp.py_func.__qualname__,
                            "module": _short(disp.py_func.__module__),
                            "sig": sig, "self_s": total - nested, "total_s": total,
                            "top": not stack})

    import mpdopt_cli

    with event.install_listener("numba:compile", Listener()):
        problem = mpdopt_cli.load_problem(path)
        t = time.perf_counter()
        result = mpdopt_cli.solve(problem, backend=backend)
        wall = time.perf_counter() - t
    print(json.dumps({"records": records, "cpu_s": time.process_time() - cpu0,
                      "solve_wall_s": wall, "J": float(result.cost), "nit": int(result.nit)}))


def run(path: str, backend: str | None) -> dict:
    """The child's report for one problem, on a fresh empty cache folder."""
    with tempfile.TemporaryDirectory(prefix="mpdopt-compile-") as cache:
        env = dict(os.environ, MPDOPT_CACHE_DIR=cache)
        cmd = [sys.executable, __file__, "--child", path]
        if backend:
            cmd += ["--backend", backend]
        out = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def report(path: str, data: dict, top: int) -> dict:
    recs = sorted(data["records"], key=lambda r: -r["self_s"])
    compile_s = sum(r["total_s"] for r in data["records"] if r["top"])
    print(f"\n== {path}: {len(recs)} compiles, {compile_s:.1f} s in numba compiles, "
          f"process CPU {data['cpu_s']:.1f} s; J = {data['J']!r}, iterations {data['nit']}")
    print(f"   {'self s':>7} {'incl s':>7}  function (module) signature")
    for r in recs[:top]:
        sig = r["sig"] if len(r["sig"]) < 110 else r["sig"][:107] + "..."
        print(f"   {r['self_s']:7.2f} {r['total_s']:7.2f}  {r['name']} ({r['module']}) ({sig})")
    by_name: dict[str, int] = {}
    for r in recs:
        by_name[r["name"]] = by_name.get(r["name"], 0) + 1
    repeated = {k: v for k, v in by_name.items() if v > 1}
    if repeated:
        print("   compiled more than once:", ", ".join(f"{k} x{v}" for k, v in repeated.items()))
    return {"problem": path, "compiles": len(recs), "compile_s": compile_s,
            "cpu_s": data["cpu_s"], "J": data["J"], "nit": data["nit"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("problems", nargs="*", default=DEFAULT)
    ap.add_argument("--backend", choices=["numba", "numpy"], default=None)
    ap.add_argument("--top", type=int, default=40, help="functions listed per problem")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args.problems[0], args.backend)
        return
    totals = [report(p, run(p, args.backend), args.top) for p in args.problems]
    if args.json:
        args.json.write_text(json.dumps(totals, indent=1))


if __name__ == "__main__":
    main()
