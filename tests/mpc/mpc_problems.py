"""Small problem files for the closed-loop tests (numpy backend, a few steps)."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

MPDOPT = Path(sys.executable).with_name("mpdopt")


def lq_text(mpc: str, *, steps: int = 10, solver: str = "", phases: int = 1,
            smoothing: bool = False, plant_mass: bool = False) -> str:
    """The LQ double integrator x'' = u/mass (mass = 1) over 2 s, with an ``[mpc]`` table.

    Two phases split the 2 s in halves with the same dynamics and different weights.
    """
    table = [
        'name = "lq-mpc"', 'states = ["x", "v"]', 'controls = ["u"]',
        "[parameters]", "mass = 1.0",
        "[initial]", "x = 1.0", "v = 0.0",
    ]
    if smoothing:
        table += ["[smoothing]", "enabled = true", "Qv = 0.01"]
    for i in range(phases):
        table += ["[[phases]]", f'name = "p{i + 1}"', f"duration = {2.0 / phases!r}",
                  f"steps = {steps // phases}",
                  "[phases.dynamics]", 'x = "v"', 'v = "u/mass"',
                  "[phases.cost]", f"Qx = [{1.0 + i}, 1.0]", "Qu = 0.1"]
        if i == phases - 1:
            table += ["[phases.point_constraint]", 'f = ["x", "v"]', "Q = 100"]
    table += ["[solver]", 'method = "lbfgs"', 'backend = "numpy"', "max_iter = 400",
              "gtol = 1e-12", "continuation = []", solver, mpc]
    return "\n".join(table) + "\n"


def write(tmp_path: Path, text: str, name: str = "p.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def run_mpdopt(*args, cwd, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(MPDOPT), *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, env={**os.environ, "COLUMNS": "100"}, timeout=300)
    if check and proc.returncode != 0:
        raise AssertionError(f"mpdopt {' '.join(map(str, args))} exited {proc.returncode}\n"
                             f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


def read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]
