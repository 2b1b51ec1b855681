"""After ``prepare``, a solve of an example compiles and loads nothing more.

numba compiles a kernel, or loads its cached machine code, on the kernel's
first call with a new signature; the first solve in a process would count
that as solve time.  A fresh interpreter (no earlier test has called any
kernel) prepares three examples, one per path of the default methods (ddp
on an exactly quadratic J, ddp with optimised durations, L-BFGS with enough
iterations for its compiled two-loop recursion), then solves each and lists
every numba dispatcher of mpdopt's modules whose signatures grew during the
solve.  Nothing here is timed.
"""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

PROBLEMS = Path(__file__).resolve().parents[2] / "problems"

SCRIPT = textwrap.dedent("""
    import json, sys
    from numba.core.dispatcher import Dispatcher
    from mpdopt_cli.api import prepare, solve
    from mpdopt_cli.spec import load_problem

    def signatures():
        found = {}
        for name, module in list(sys.modules.items()):
            if name.startswith("mpdopt") and module is not None:
                for attr, value in list(vars(module).items()):
                    if isinstance(value, Dispatcher):
                        found[f"{name}.{attr}"] = len(value.signatures)
        return found

    report = {}
    for case, (path, overrides) in json.loads(sys.argv[1]).items():
        prep = prepare(load_problem(path, overrides))
        known = "quadratic" in vars(prep)  # the cached structure test, if done
        before = signatures()
        result = solve(prep)
        after = signatures()
        report[case] = {"method": result.method, "nit": result.nit,
                        "quadratic_known": known,
                        "grew": sorted(k for k in after if after[k] > before.get(k, 0))}
    print(json.dumps(report))
""")

CASES = {
    "ddp, quadratic": (str(PROBLEMS / "lq-double-integrator.toml"), []),
    "ddp, durations": (str(PROBLEMS / "min-time-double-integrator.toml"), []),
    "lbfgs": (str(PROBLEMS / "lq-double-integrator.toml"),
              ["solver.method=lbfgs", "solver.max_iter=20"]),
}


def test_a_solve_after_prepare_calls_no_kernel_for_the_first_time():
    proc = subprocess.run([sys.executable, "-c", SCRIPT, json.dumps(CASES)],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert {case: r["method"] for case, r in report.items()} == {
        "ddp, quadratic": "ddp", "ddp, durations": "ddp", "lbfgs": "lbfgs"}
    assert report["lbfgs"]["nit"] > 5  # the compiled recursion runs from 5 pairs on
    assert {case: r["grew"] for case, r in report.items()} == {case: [] for case in CASES}
    # ddp's default stages depend on the symbolic structure test: done in prepare
    assert report["ddp, quadratic"]["quadratic_known"]
