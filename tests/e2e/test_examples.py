"""Every example in problems/ solves with exit 0 through the real command.

Each run's trajectory.csv is read back and its controls re-integrated with
the reference (numpy) backend, independent of the compiled backend that
solved it: the states must match the CSV and the cost summary.json's J, to
1e-9 relative (both are the same RK4 in float64; the CSV holds 17 digits).

The results folders are kept under the session's base temporary folder,
``examples/<stem>``, where tests/problems/test_problems_table.py (and
tests/optima/test_bounds.py for the minimum-time example) read the same results
instead of solving an example a second time.

The solves are the slow part (each example compiles its own kernels), and
the test process itself uses one core: tests/conftest.py starts the solves
of the examples selected in the session as soon as collection ends, one at
a time, in a thread beside the session; each test here, moved to the end of
the session, checks its example's run.  A test that comes before the thread
reached its example runs the solve itself.
"""

import csv
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from mpdopt_cli.api import Prepared, evaluate_controls
from mpdopt_cli.spec import load_problem

ROOT = Path(__file__).resolve().parents[2]
PROBLEMS = sorted((ROOT / "problems").glob("*.toml"))
MPDOPT = Path(sys.executable).with_name("mpdopt")


def run_mpdopt(*args, cwd, check=True, env=None):
    proc = subprocess.run([str(MPDOPT), *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, env={**os.environ, "COLUMNS": "100", **(env or {})},
                          timeout=600)
    if check and proc.returncode != 0:
        raise AssertionError(f"mpdopt {' '.join(map(str, args))} exited {proc.returncode}\n"
                             f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


class BackgroundSolves:
    """The examples' ``mpdopt solve`` runs, one at a time in a thread.

    Each example is solved once, by whichever comes first: the thread, or
    the example's test (:meth:`result`), which then runs it in the
    foreground; a test whose example the thread is solving waits for it.
    """

    def __init__(self, paths, base: Path) -> None:
        self._lock = threading.Lock()
        self._base = base
        self._state: dict[str, str] = {p.stem: "pending" for p in paths}
        self._done: dict[str, subprocess.CompletedProcess | BaseException] = {}
        self._finished = {p.stem: threading.Event() for p in paths}
        self._paths = list(paths)
        # The session's environment as collection left it: a test may change
        # os.environ for a while (a cache folder of its own), which no solve
        # started meanwhile may take.
        self._env = {**os.environ, "COLUMNS": "100"}
        self._stop = False
        self._proc: subprocess.Popen | None = None
        self._thread = threading.Thread(target=self._work, name="example-solves",
                                        daemon=True)

    def start(self) -> None:
        self._thread.start()

    def covers(self, path: Path) -> bool:
        return path.stem in self._state

    def folder(self, path: Path) -> Path:
        """The results folder of the example's run."""
        return self._base / path.stem

    def stop(self) -> None:
        """No further solves; the one under way is ended (the session is over)."""
        with self._lock:
            self._stop = True
            proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.kill()

    def _claim(self, stem: str) -> bool:
        with self._lock:
            if self._stop or self._state.get(stem) != "pending":
                return False
            self._state[stem] = "running"
            return True

    def _solve(self, path: Path, background: bool) -> None:
        out = self._base / path.stem
        try:
            args = [str(MPDOPT), "solve", str(path), "--out", str(out), "--quiet"]
            cwd = self._base.parent / "example-runs" / path.stem
            cwd.mkdir(parents=True, exist_ok=True)
            out.parent.mkdir(parents=True, exist_ok=True)
            proc = subprocess.Popen(args, cwd=cwd, env=self._env, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)
            with self._lock:
                self._proc = proc if background else self._proc
            try:
                # longer than a foreground run's limit: on a machine shared
                # with other work the thread's solves get less of a core
                stdout, stderr = proc.communicate(timeout=1800 if background else 600)
            except subprocess.TimeoutExpired:
                proc.kill()
                stdout, stderr = proc.communicate()
            result: subprocess.CompletedProcess | BaseException = subprocess.CompletedProcess(
                args, proc.returncode, stdout, stderr)
        except BaseException as exc:  # noqa: BLE001 - reported by the example's test
            result = exc
        with self._lock:
            if background:
                self._proc = None
            self._done[path.stem] = result
            self._state[path.stem] = "done"
        self._finished[path.stem].set()

    def _work(self) -> None:
        for path in self._paths:
            if self._claim(path.stem):
                self._solve(path, background=True)

    def result(self, path: Path) -> subprocess.CompletedProcess:
        """The example's run, solved here if the thread has not begun it."""
        if self._claim(path.stem):
            self._solve(path, background=False)
        self._finished[path.stem].wait()
        result = self._done[path.stem]
        if isinstance(result, BaseException):
            raise result
        return result


#: Set by tests/conftest.py when collection ends (None: each test solves its own).
BACKGROUND: BackgroundSolves | None = None


def start_in_background(items, base: Path) -> None:
    """Start the solves of the examples whose tests are among ``items``."""
    global BACKGROUND
    wanted = {item.callspec.params["path"] for item in items
              if getattr(item, "originalname", None) == "test_example_solves_and_reintegrates"}
    if wanted:
        # first the examples whose compiled kernels tests earlier in the
        # session also use (test_cli.py's, then test_first_call.py's)
        order = sorted((p for p in PROBLEMS if p in wanted),
                       key=lambda p: (p.stem not in SHARED, SHARED.index(p.stem)
                                      if p.stem in SHARED else 0, p.stem))
        BACKGROUND = BackgroundSolves(order, base / "examples")
        BACKGROUND.start()


#: Examples other tests solve with the same model, in the order they come.
SHARED = ["lq-double-integrator", "pendulum-swingup", "min-time-double-integrator",
          "lotka-volterra-fishing"]


def stop_background() -> None:
    if BACKGROUND is not None:
        BACKGROUND.stop()


def read_csv(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


@pytest.mark.slow
@pytest.mark.parametrize("path", PROBLEMS, ids=[p.stem for p in PROBLEMS])
def test_example_solves_and_reintegrates(path, tmp_path, tmp_path_factory):
    res = tmp_path_factory.getbasetemp() / "examples" / path.stem
    res.parent.mkdir(exist_ok=True)
    background = BACKGROUND
    if background is None or not background.covers(path):
        run_mpdopt("solve", path, "--out", res, "--quiet", cwd=tmp_path)
    else:
        proc = background.result(path)
        assert proc.returncode == 0, (f"mpdopt solve {path.name} exited {proc.returncode}\n"
                                      f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    summary = json.loads((res / "summary.json").read_text())
    assert summary["converged"] is True
    for name in ("cost.png", "states.png", "controls.png"):
        assert (res / name).stat().st_size > 1000

    header, rows = read_csv(res / "trajectory.csv")
    problem = load_problem(path)
    states, controls = problem.states, problem.controls
    smoothing = problem.smoothing_enabled
    assert header == (["t", "phase"] + states + controls
                      + ([f"{c}_rate" for c in controls] if smoothing else []))
    prep = Prepared(problem, "numpy")
    cols = {name: k for k, name in enumerate(header)}
    inputs, durations, start = [], [], 0
    for ph in summary["phases"]:
        block = rows[start:start + ph["steps"] + 1]
        start += ph["steps"] + 1
        assert {r[1] for r in block} == {ph["name"]}
        names = [f"{c}_rate" for c in controls] if smoothing else controls
        inputs.append(np.array([[float(r[cols[c]]) for c in names] for r in block[:-1]])
                      .reshape(ph["steps"], len(names)))
        durations.append(ph["t_end"] - ph["t_start"])
    assert start == len(rows)
    ev = evaluate_controls(prep, inputs, np.array(durations))
    assert ev.cost == pytest.approx(summary["cost"], rel=1e-9)
    csv_states = np.array([[float(r[cols[s]]) for s in states] for r in rows])
    model_states = np.vstack(ev.states)[:, :len(states)]
    np.testing.assert_allclose(csv_states, model_states, rtol=1e-9,
                               atol=1e-9 * np.abs(model_states).max())
