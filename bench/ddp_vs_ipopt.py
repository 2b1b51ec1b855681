"""The default method against CasADi + Ipopt, time to solution only:
``python bench/ddp_vs_ipopt.py [NAME ...]`` (all of problems/ without names).

One line per example: iterations and the median ``solve_s`` of repeated
solves (numba backend, the file's settings), Ipopt's iterations and time on
the same discrete problem (``casadi_ref.solve_casadi``), their ratio and the
relative difference of J.  A quicker repeat of table 1's default-method rows
of ``make bench``, for medians over several runs on a noisy machine.
"""

import glob
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from casadi_ref import solve_casadi  # noqa: E402
from timing import repeated  # noqa: E402

from mpdopt_cli import load_problem, prepare, solve  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main(names: list[str]) -> None:
    names = names or [Path(p).stem for p in sorted(glob.glob(str(ROOT / "problems" / "*.toml")))]
    for name in names:
        prep = prepare(load_problem(ROOT / "problems" / f"{name}.toml"), backend="numba")
        runs = []
        res, _ = repeated(lambda: runs.append(solve(prep)) or runs[-1], min_total_s=0.5,
                          max_repeats=7)
        t = float(np.median([r.timings["solve_s"] for r in runs]))
        ref = solve_casadi(prep.compiled.symbolic, repeats=5, min_total_s=1.0)
        print(f"{name:28s} {res.method:5s} it {res.nit:3d} {t * 1e3:8.2f} ms | "
              f"Ipopt it {ref.iterations:3d} {ref.solve_s * 1e3:8.2f} ms | "
              f"ratio {t / ref.solve_s:.2f} | dJ {(res.cost - ref.cost) / abs(ref.cost):+.1e}",
              flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
