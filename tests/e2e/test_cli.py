"""The commands a user runs, end to end, through the installed `mpdopt`."""

import json
import signal
import subprocess
import time

from PIL import Image

from tests.e2e.test_examples import MPDOPT, ROOT, read_csv, run_mpdopt

LQ = ROOT / "problems" / "lq-double-integrator.toml"
PENDULUM = ROOT / "problems" / "pendulum-swingup.toml"


def test_solve_json_prints_the_summary(tmp_path):
    proc = run_mpdopt("solve", LQ, "--out", tmp_path / "r", "--json", "--quiet", cwd=tmp_path)
    printed = json.loads(proc.stdout)
    written = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert printed == written
    assert printed["converged"] and printed["problem"] == "lq-double-integrator"
    assert set(printed["timings"]) >= {"load_s", "compile_s", "solve_s", "write_s"}
    assert printed["cost_history"][0] > printed["cost_history"][-1] == printed["cost"]


def test_set_changes_the_result(tmp_path):
    base = json.loads(run_mpdopt("solve", LQ, "--out", tmp_path / "a", "--json", "-q",
                                 cwd=tmp_path).stdout)
    # lbfgs on the reference backend for the changed model (a weight is a
    # constant of the compiled kernels): an optimum either way (tests/optimize
    # holds ddp to the LQ optimum), without compiling a second model.
    heavier = json.loads(run_mpdopt("solve", LQ, "--out", tmp_path / "b", "--json", "-q",
                                    "--method", "lbfgs", "--backend", "numpy",
                                    "--set", "phases[0].cost.Qu=1.0",
                                    "--set", "phases[0].steps=50", cwd=tmp_path).stdout)
    assert heavier["phases"][0]["steps"] == 50
    assert heavier["cost"] > base["cost"]  # a costlier control can only raise the optimum
    header, rows = read_csv(tmp_path / "b" / "trajectory.csv")
    assert len(rows) == 51


def test_init_warm_start_needs_fewer_iterations(tmp_path):
    opts = ("--json", "-q", "--set", "phases[0].steps=60")
    cold = json.loads(run_mpdopt("solve", PENDULUM, "--out", tmp_path / "a", *opts,
                                 cwd=tmp_path).stdout)
    warm = json.loads(run_mpdopt("solve", PENDULUM, "--out", tmp_path / "b", *opts,
                                 "--init", tmp_path / "a", cwd=tmp_path).stdout)
    assert cold["converged"] and warm["converged"]
    assert warm["cost_history"][0] == cold["cost"] or \
        abs(warm["cost_history"][0] - cold["cost"]) <= 1e-9 * cold["cost"]
    assert warm["iterations"] < cold["iterations"] / 5
    # On a finer grid the controls are resampled: the start is already close.
    finer = json.loads(run_mpdopt("solve", PENDULUM, "--out", tmp_path / "c", "--json", "-q",
                                  "--set", "phases[0].steps=90", "--init", tmp_path / "a",
                                  "--max-iter", "1", cwd=tmp_path, check=False).stdout)
    assert finer["cost_history"][0] < 0.05 * cold["cost_history"][0]


def test_check_prints_the_model(tmp_path):
    proc = run_mpdopt("check", PENDULUM, cwd=tmp_path)
    assert "states" in proc.stdout and "theta" in proc.stdout
    assert "steps" in proc.stdout


def test_schema_and_version(tmp_path):
    schema = json.loads(run_mpdopt("schema", cwd=tmp_path).stdout)
    assert "phases" in schema["properties"]
    assert run_mpdopt("--version", cwd=tmp_path).stdout.startswith("mpdopt ")
    for cmd in ("solve", "check", "plot", "schema"):
        assert "Example" in run_mpdopt(cmd, "--help", cwd=tmp_path).stdout


def test_progress_has_no_control_characters_when_piped(tmp_path):
    proc = run_mpdopt("solve", LQ, "--out", tmp_path / "r", cwd=tmp_path)
    text = proc.stderr + proc.stdout
    assert "iter" in text and "J =" in text
    assert not any(ord(c) < 32 and c not in "\n\t" for c in text), repr(text[:500])


def test_figures_gif_and_plot(tmp_path):
    run_mpdopt("solve", PENDULUM, "--out", tmp_path / "p", "-q",
               "--set", "phases[0].steps=60", cwd=tmp_path)
    with Image.open(tmp_path / "p" / "animation.gif") as gif:
        # 3 s at 20 frames per second of simulated time.
        assert gif.n_frames == 60
    for name in ("cost.png", "states.png", "controls.png"):
        with Image.open(tmp_path / "p" / name) as png:
            assert png.size[0] > 500
    before = (tmp_path / "p" / "states.png").stat().st_mtime_ns
    time.sleep(0.01)
    run_mpdopt("plot", tmp_path / "p", cwd=tmp_path)
    assert (tmp_path / "p" / "states.png").stat().st_mtime_ns > before
    run_mpdopt("solve", LQ, "--out", tmp_path / "l", "-q", cwd=tmp_path)
    run_mpdopt("plot", tmp_path / "l", tmp_path / "l", "--out", tmp_path / "cmp", cwd=tmp_path)
    assert (tmp_path / "cmp" / "cost.png").stat().st_size > 1000


def test_ctrl_c_writes_the_best_iterate(tmp_path):
    proc = subprocess.Popen([str(MPDOPT), "solve", str(PENDULUM), "--out", str(tmp_path / "r"),
                             "--set", "solver.max_iter=1000000", "--set", "solver.tol=0",
                             "--set", "solver.gtol=0", "--backend", "numpy"],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=_default_sigint)
    # Wait for the optimisation to start (progress lines on stderr); on an
    # empty cache the ddp kernels compile first (minutes on a loaded machine).
    deadline = time.time() + 600
    line = ""
    while time.time() < deadline and "iter" not in line:
        line = proc.stderr.readline()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["converged"] is False and "interrupt" in summary["message"]
    assert summary["cost"] <= summary["cost_history"][0]


def _default_sigint() -> None:
    """Start the command as a terminal would: Ctrl-C at its default disposition.

    A test run launched in the background by a shell without job control
    ignores SIGINT, and a child inherits that; the command would then never
    see the signal this test sends.
    """
    signal.signal(signal.SIGINT, signal.SIG_DFL)
