"""``mpdopt batch`` never loses its tables, and one file cannot hang it.

Every output path is checked before the first run (exit 2, nothing run, no
folder made); run folders never take the names of the tables or the report;
``--timeout`` makes a run past its limit a failed run while the others go on.
The quick file is the linear-quadratic problem of ``test_batch.py``; the
slow one is the same problem with 50,000 steps, badly conditioned weights
and steepest descent to a gradient of 1e-14, which runs for many minutes
(|g| is still 1e-3 after 230 iterations and a minute).
"""

import csv
import json
import time
import xml.etree.ElementTree as ET

import pytest

from mpdopt_cli.commands.batch import plan_runs
from tests.e2e.test_batch import LQ
from tests.e2e.test_examples import run_mpdopt

SLOW = (LQ.replace("steps = 20", "steps = 50000")
        .replace('method = "lbfgs"', 'method = "sd"')
        .replace("Qx = [1.0, 0.1]", "Qx = [1e4, 1.0]").replace("Qu = 0.1", "Qu = 1e-4")
        .replace("max_iter = 200", "max_iter = 1000000").replace("gtol = 1e-10", "gtol = 1e-14"))


def rows(path):
    with open(path, newline="") as fh:
        return {r["name"]: r for r in csv.DictReader(fh)}


def test_a_file_named_like_a_table_gets_another_folder(tmp_path):
    (tmp_path / "batch.csv.toml").write_text(LQ)
    (tmp_path / "BATCH.JSON.yaml").write_text("{}")  # bad input, named like the other table
    out = tmp_path / "out"
    proc = run_mpdopt("batch", tmp_path / "batch.csv.toml", tmp_path / "BATCH.JSON.yaml",
                      "--out", out, "--jobs", "1", "--no-figures", "--junit",
                      out / "junit.xml", cwd=tmp_path, check=False)
    assert proc.returncode == 2, proc.stderr  # the yaml file is bad input, recorded
    assert "Traceback" not in proc.stderr
    table = rows(out / "batch.csv")
    assert set(table) == {"batch.csv-2", "BATCH.JSON-2"}
    assert table["batch.csv-2"]["status"] == "converged"
    assert (out / "batch.csv").is_file() and (out / "batch.json").is_file()
    assert (out / "batch.csv-2" / "summary.json").is_file()
    ET.parse(out / "junit.xml")


def test_run_folders_avoid_the_report_and_its_folder(tmp_path):
    specs = plan_runs([tmp_path / "junit.toml", tmp_path / "ci.toml", tmp_path / "batch.csv.toml"],
                      tmp_path / "out", reserved=["batch.csv", "batch.json", "junit.xml",
                                                  "ci"])
    assert [s.name for s in specs] == ["junit", "ci-2", "batch.csv-2"]


@pytest.mark.parametrize("make, args, message", [
    (lambda d: (d / "j").mkdir(), ["--junit", "j"], "is a folder"),
    (lambda d: (d / "o").write_text("x"), [], "exists and is not a folder"),
    (lambda d: (d / "f").write_text("x"), ["--junit", "f/junit.xml"], "not a folder"),
    (lambda d: None, ["--junit", "o/batch.csv"], "the batch's own table"),
    (lambda d: (d / "o").mkdir() or (d / "o" / "batch.json").mkdir(), [], "is a folder"),
])
def test_bad_output_paths_exit_2_before_any_run(tmp_path, make, args, message):
    (tmp_path / "p.toml").write_text(LQ)
    make(tmp_path)
    before = sorted(p.name for p in tmp_path.rglob("*"))
    start = time.perf_counter()
    proc = run_mpdopt("batch", "p.toml", "--out", "o", *args, cwd=tmp_path, check=False)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # nothing run or made
    assert time.perf_counter() - start < 60


def test_timeout_bad_values_and_dask(tmp_path):
    (tmp_path / "p.toml").write_text(LQ)
    for value in ("0", "-1", "nan"):
        proc = run_mpdopt("batch", "p.toml", "--out", "o", "--timeout", value,
                          cwd=tmp_path, check=False)
        assert proc.returncode == 2 and "--timeout" in proc.stderr, proc.stderr
    proc = run_mpdopt("batch", "p.toml", "--out", "o", "--timeout", "5", "--dask",
                      "tcp://127.0.0.1:1", cwd=tmp_path, check=False)
    assert proc.returncode == 2 and "--timeout" in proc.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("backend, steps, limit", [("numba", 50000, 60), ("numpy", 5000, 20)])
def test_a_run_past_the_timeout_fails_and_the_others_go_on(tmp_path, backend, steps, limit):
    # numpy: fewer steps, so the optimiser is past its first sweeps (where a
    # stop leaves a best iterate) well before the limit.  numba: the limit
    # leaves room for the cold compile of the model (the time counts against
    # it) on a machine whose other core runs another test process.
    (tmp_path / "good.toml").write_text(LQ)
    (tmp_path / "slow.toml").write_text(SLOW.replace("steps = 50000", f"steps = {steps}"))
    out, junit = tmp_path / "out", tmp_path / "junit.xml"
    start = time.perf_counter()
    proc = run_mpdopt("batch", "good.toml", "slow.toml", "--out", out, "--jobs", "2",
                      "--timeout", str(limit), "--backend", backend, "--no-figures",
                      "--junit", junit, cwd=tmp_path, check=False)
    elapsed = time.perf_counter() - start
    assert proc.returncode == 1, proc.stderr
    table = rows(out / "batch.csv")
    assert table["good"]["status"] == "converged"
    slow = table["slow"]
    assert slow["status"] == "failed"
    assert slow["message"].startswith(f"timed out after {limit} s"), proc.stderr
    # Stopped as Ctrl-C stops a solve: its best iterate is in its folder.
    summary = json.loads((out / "slow" / "summary.json").read_text())
    assert float(slow["cost"]) == summary["cost"] and summary["converged"] is False
    assert limit <= float(slow["wall_time_s"]) < limit + 30
    assert elapsed < 240
    record = {r["name"]: r for r in json.loads((out / "batch.json").read_text())["runs"]}
    assert record["slow"]["exit_code"] == 1
    case = {c.get("name"): c for c in ET.parse(junit).getroot().iter("testcase")}
    assert case["slow"].find("failure").get("message").startswith("timed out after")
    assert case["good"].find("failure") is None
