"""`mpdopt mpc` end to end: bad input, --runs, Ctrl-C."""

from __future__ import annotations

import json
import signal
import subprocess
import time

import pytest
from typer.testing import CliRunner

from mpdopt_cli.cli import app
from tests.mpc.mpc_problems import MPDOPT, lq_text, read_csv, run_mpdopt, write

GOOD = '[mpc]\nsample_time = 0.4\nmax_iter = 5\n[mpc.plant]\nprocess_noise = { v = 0.02 }\n'


@pytest.mark.parametrize("mpc, key, words", [
    ("", "mpc", "no [mpc] table"),
    ("[mpc]\nsample_time = 0.3\n", "mpc.sample_time", "not a whole number"),
    ("[mpc]\nsample_time = 0.4\n[mpc.plant]\ninitial = { vv = 1 }\n",
     "mpc.plant.initial.vv", "did you mean 'v'"),
    ("[mpc]\nsample_time = 0.4\nsampletime = 1\n", "mpc.sampletime", ""),
    ("[mpc]\nsample_time = 0.4\n[mpc.plant]\ndisturbance = { v = \"0.1*w\" }\n",
     "mpc.plant.disturbance.v", "w"),
], ids=["no-table", "ts-steps", "unknown-state", "unknown-key", "unknown-name"])
def test_bad_input_exits_2_and_writes_nothing(tmp_path, mpc, key, words):
    # in-process (the command's own function and error boundary): no start-up per case
    path = write(tmp_path, lq_text(mpc))
    result = CliRunner().invoke(app, ["mpc", str(path), "--out", str(tmp_path / "r")],
                                env={"COLUMNS": "200", "NO_COLOR": "1"})
    text = " ".join(result.output.split())
    assert result.exit_code == 2, result.output
    assert f"`{key}`" in text and words in text and "p.toml" in text
    assert result.exception is None or isinstance(result.exception, SystemExit)
    assert not (tmp_path / "r").exists()


def test_runs_writes_one_row_per_seed(tmp_path):
    path = write(tmp_path, lq_text(GOOD))
    proc = run_mpdopt("mpc", path, "--out", tmp_path / "r", "--runs", "3", "--json",
                      cwd=tmp_path)
    summary = json.loads(proc.stdout)
    header, rows = read_csv(tmp_path / "r" / "runs.csv")
    assert len(rows) == 3
    assert [int(r[header.index("seed")]) for r in rows] == [0, 1, 2]
    costs = [float(r[header.index("closed_loop_cost")]) for r in rows]
    assert len(set(costs)) == 3  # each seed its own noise
    assert summary["runs"][0]["closed_loop_cost"] == summary["closed_loop_cost"] == costs[0]
    assert (tmp_path / "r" / "runs.png").stat().st_size > 0


def test_ctrl_c_writes_the_partial_loop_and_exits_130(tmp_path):
    text = lq_text("[mpc]\nsample_time = 0.05\nmax_iter = 50\n", steps=40)
    path = write(tmp_path, text)
    proc = subprocess.Popen([str(MPDOPT), "mpc", str(path), "--out", str(tmp_path / "r")],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=_default_sigint)
    # Wait for the loop to start; on an empty cache the model compiles first
    # (minutes on a loaded 2-core machine), and a signal then is another test.
    deadline = time.time() + 600
    line = ""
    while time.time() < deadline and "sample" not in line:
        line = proc.stderr.readline()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["status"] == 3 and "interrupted" in summary["message"]
    _, rows = read_csv(tmp_path / "r" / "closed_loop.csv")
    assert 2 <= len(rows) < 41  # the samples run, and the row where it stopped
    assert summary["samples"] == len(rows) - 1


def test_runs_on_a_dask_cluster(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    from mpdopt_cli.commands.mpc import run_mpc_command
    path = write(tmp_path, lq_text(GOOD))
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        code = run_mpc_command(path, out=tmp_path / "r", runs=2, quiet=True,
                               dask=cluster.scheduler_address)
    assert code == 0
    header, rows = read_csv(tmp_path / "r" / "runs.csv")
    assert [int(r[header.index("seed")]) for r in rows] == [0, 1]


def test_a_plant_that_blows_up_exits_1_with_the_partial_loop(tmp_path):
    from mpdopt_cli.commands.mpc import run_mpc_command
    blowup = ('[mpc]\nsample_time = 0.4\nmax_iter = 2\n[mpc.plant]\n'
              'disturbance = { v = "log(0.9 - t)" }\n')
    path = write(tmp_path, lq_text(blowup))
    code = run_mpc_command(path, out=tmp_path / "r", quiet=True)
    assert code == 1
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["status"] == 1 and "not finite" in summary["message"]
    _, rows = read_csv(tmp_path / "r" / "closed_loop.csv")
    assert len(rows) == summary["samples"] + 1 < 6


def _default_sigint() -> None:
    """Start the command as a terminal would: Ctrl-C at its default disposition.

    A test run launched in the background by a shell without job control
    ignores SIGINT, and a child inherits that; the command would then never
    see the signal this test sends.
    """
    signal.signal(signal.SIGINT, signal.SIG_DFL)
