"""Time of writing a results folder, per file: ``python bench/write.py``.

Each problem is solved once (tape backend, in this process) and its Result
pickled; every measurement then runs in a fresh interpreter, as ``mpdopt
solve`` pays it: importing the figure module (matplotlib), then each figure
and the animation in the order :func:`mpdopt_cli.report.write_results` draws
them (the first figure pays matplotlib's first-use costs: fonts, the Agg
renderer), then the whole ``write_results`` once more into another folder
(everything warm); then the whole ``write_results`` alone in a fresh
process, with the figures drawn beside the GIF by a second process and
without it ("serial").  Medians over ``--runs`` fresh processes, wall seconds,
with the process's CPU seconds beside them (a busy machine inflates wall
more than CPU).

Run from the repository root: ``.venv/bin/python bench/write.py [--runs N]
[--cache DIR] [names...]``; names are problem files under ``problems/`` without
``.toml`` (default: cartpole-swingup, cartpole-track-limit,
rover-upright-guard).
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
DEFAULT = ["cartpole-swingup", "cartpole-track-limit", "rover-upright-guard"]

PROBE = r"""
import json, pickle, sys, time, shutil
from pathlib import Path
wall, cpu = time.perf_counter, time.process_time
out = {}
def mark(name, t0, c0):
    out[name] = [wall() - t0, cpu() - c0]
import sympy  # noqa: F401  (the solve before the write has loaded it)
result = pickle.load(open(sys.argv[1], "rb"))
folder = Path(sys.argv[2])
folder.mkdir()
t0, c0 = wall(), cpu()
from mpdopt_cli.report import figures
mark("import figures", t0, c0)
from mpdopt_cli.report.csv import has_constraints
from mpdopt_cli.report.folder import animation_table
from mpdopt_cli.report.animation import render_animation
runs = [(None, result)]
for name, draw in [("cost.png", figures.draw_cost), ("states.png", figures.draw_states),
                   ("controls.png", figures.draw_controls)]:
    t0, c0 = wall(), cpu()
    draw(runs, folder / name)
    mark(name, t0, c0)
if has_constraints(result):
    t0, c0 = wall(), cpu()
    figures.draw_constraints(runs, folder / "constraints.png")
    mark("constraints.png", t0, c0)
table = animation_table(result)
if table is not None:
    t0, c0 = wall(), cpu()
    render_animation(result, table, folder / "animation.gif")
    mark("animation.gif", t0, c0)
from mpdopt_cli.report import write_results
t0, c0 = wall(), cpu()
write_results(result, folder.with_name(folder.name + "-whole"))
mark("write_results, warm", t0, c0)
print(json.dumps(out))
"""

#: The whole write as ``mpdopt solve`` pays it: a fresh process, nothing of
#: matplotlib loaded; CPU includes the second process that draws figures
#: (argv[3] "serial" keeps it all in one process, "beside" uses the second
#: process even on a busy machine).
WHOLE = r"""
import json, pickle, resource, sys, time
from pathlib import Path
import sympy  # noqa: F401  (the solve before the write has loaded it)
result = pickle.load(open(sys.argv[1], "rb"))
import mpdopt_cli.report.folder as folder
if sys.argv[3] == "serial":
    folder._can_fork = lambda: False
elif hasattr(folder, "_spare_core"):
    folder._spare_core = lambda: True  # the copy whatever the load
t0, c0 = time.perf_counter(), time.process_time()
folder.write_results(result, Path(sys.argv[2]))
kids = resource.getrusage(resource.RUSAGE_CHILDREN)
print(json.dumps({f"write_results, fresh, {sys.argv[3]}":
                  [time.perf_counter() - t0,
                   time.process_time() - c0 + kids.ru_utime + kids.ru_stime]}))
"""


def solve(name: str, where: Path, cache: Path | None) -> Path:
    """Solve ``problems/NAME.toml`` on the tape backend and pickle the Result
    (or reuse ``cache/NAME.pkl``, so two versions of the code can be timed on
    the same results)."""
    if cache is not None and (cache / f"{name}.pkl").exists():
        return cache / f"{name}.pkl"
    from mpdopt_cli import api

    result = api.solve(ROOT / "problems" / f"{name}.toml", backend="tape")
    path = (cache or where) / f"{name}.pkl"
    path.write_bytes(pickle.dumps(result))
    return path


def _run(code: str, *args: str) -> dict[str, list[float]]:
    env = dict(os.environ, MPDOPT_BACKGROUND_COMPILE="0")
    done = subprocess.run([sys.executable, "-c", code, *args], capture_output=True,
                          text=True, env=env, cwd=ROOT, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def probe(pickled: Path, where: Path, k: int) -> dict[str, list[float]]:
    """One fresh process timing the parts, then two timing the whole write."""
    folder = where / f"{pickled.stem}-{k}"
    out = _run(PROBE, str(pickled), str(folder))
    whole = (WHOLE if "_can_fork" in (ROOT / "mpdopt_cli" / "report" / "folder.py").read_text()
             else WHOLE.replace('folder._can_fork = lambda: False', 'pass'))
    for mode in ("serial", "beside"):
        out.update(_run(whole, str(pickled), str(folder) + f"-{mode}", mode))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", default=DEFAULT)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--cache", type=Path, default=None,
                        help="folder of pickled results to reuse (written when missing)")
    args = parser.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f}; medians of {args.runs} fresh processes, "
          "wall s (CPU s)")
    with tempfile.TemporaryDirectory() as tmp:
        where = Path(tmp)
        for name in args.names:
            pickled = solve(name, where, args.cache)
            samples = [probe(pickled, where, k) for k in range(args.runs)]
            print(f"\n{name}")
            total_w = total_c = 0.0
            for key in samples[0]:
                w = statistics.median(s[key][0] for s in samples)
                c = statistics.median(s[key][1] for s in samples)
                if not key.startswith("write_results"):  # the parts only
                    total_w, total_c = total_w + w, total_c + c
                print(f"  {key:<22} {w:7.3f} ({c:.3f})")
            print(f"  {'first write, total':<22} {total_w:7.3f} ({total_c:.3f})")


if __name__ == "__main__":
    main()
