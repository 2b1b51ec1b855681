"""``mpdopt batch``: many files or a sweep, records, JUnit and exit codes.

The runs use a linear-quadratic problem (x' = v, v' = u/m, quadratic cost, no
terminal penalty) of 20 steps, which solves in well under a second.  Its
discrete optimal cost is a quadratic form of the initial state, J*(s·x0) =
s²·J*(x0) exactly, so a sweep over ``initial.x`` has an independent
reference: doubling x0 must give four times the cost (to 1e-6 relative, far
above the solver's gtol = 1e-10 and far below any wrong mapping of runs).
"""

import csv
import json
import xml.etree.ElementTree as ET

import pytest

from mpdopt_cli import load_problem, solve
from mpdopt_cli.commands.batch import parse_sweeps, plan_runs, safe_name, split_values
from mpdopt_cli.errors import ProblemError
from tests.e2e.test_examples import run_mpdopt

LQ = '''
name = "lq"
states = ["x", "v"]
controls = ["u"]
[parameters]
m = 1.0
[initial]
x = 1.0
v = 0.0
[[phases]]
duration = 1.0
steps = 20
[phases.dynamics]
x = "v"
v = "u/m"
[phases.cost]
Qx = [1.0, 0.1]
Qu = 0.1
[solver]
method = "lbfgs"
max_iter = 200
tol = 0
gtol = 1e-10
'''
BAD = LQ.replace('v = "u/m"', 'v = "u/mm"')
SLOW = LQ.replace("max_iter = 200", "max_iter = 2")


def read_rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture
def problems(tmp_path):
    folder = tmp_path / "problems"
    folder.mkdir()
    for name, text in (("good", LQ), ("slow", SLOW), ("bad", BAD)):
        (folder / f"{name}.toml").write_text(text)
    (folder / "notes.txt").write_text("not a problem file")
    return folder


def test_folder_with_bad_file_exits_2_and_records_every_run(tmp_path, problems):
    out, junit = tmp_path / "out", tmp_path / "reports" / "junit.xml"
    proc = run_mpdopt("batch", problems, "--out", out, "--jobs", "2", "--junit", junit,
                      cwd=tmp_path, check=False)
    assert proc.returncode == 2, proc.stderr
    rows = read_rows(out / "batch.csv")
    assert [r["name"] for r in rows] == ["bad", "good", "slow"]  # sorted, notes.txt left out
    assert [r["status"] for r in rows] == ["bad-input", "converged", "not-converged"]
    bad, good, slow = rows
    assert "unknown name 'mm'" in bad["message"] and "phases[0].dynamics.v" in bad["message"]
    assert bad["cost"] == "" and not (out / "bad").exists()
    for row in (good, slow):
        # The record points at the folder the run wrote, and agrees with it.
        summary = json.loads((out / row["name"] / "summary.json").read_text())
        assert row["folder"] == str(out / row["name"])
        assert float(row["cost"]) == summary["cost"]
        assert int(row["iterations"]) == summary["iterations"]
        assert float(row["wall_time_s"]) > 0
    assert int(slow["iterations"]) == 2 and "max_iter" in slow["message"]
    assert (out / "good" / "cost.png").stat().st_size > 1000  # figures by default

    doc = json.loads((out / "batch.json").read_text())
    assert [r["status"] for r in doc["runs"]] == [r["status"] for r in rows]
    assert doc["runs"][1]["cost"] == float(good["cost"])
    assert doc["exit_code"] == 2 and doc["counts"]["converged"] == 1

    suite = ET.parse(junit).getroot().find("testsuite")
    assert suite.get("name") == "mpdopt"
    assert (suite.get("tests"), suite.get("failures"), suite.get("errors")) == ("3", "1", "1")
    cases = {c.get("name"): c for c in suite.iter("testcase")}
    assert sorted(cases) == ["bad", "good", "slow"]
    assert cases["good"].get("classname") == "mpdopt.good"
    assert cases["good"].find("failure") is None and cases["good"].find("error") is None
    assert "max_iter" in cases["slow"].find("failure").get("message")
    assert "unknown name 'mm'" in cases["bad"].find("error").get("message")
    assert float(cases["slow"].get("time")) > 0
    # One progress line per finished run.
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("[")]
    assert len(lines) == 3 and any("not-converged" in ln and "slow" in ln for ln in lines)


def test_exit_1_when_a_run_does_not_converge(tmp_path, problems):
    out = tmp_path / "out"
    proc = run_mpdopt("batch", problems / "good.toml", problems / "slow.toml", "--out", out,
                      "--jobs", "1", "--no-figures", "--quiet", cwd=tmp_path, check=False)
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr == ""
    assert [r["status"] for r in read_rows(out / "batch.csv")] == ["converged",
                                                                  "not-converged"]
    assert not (out / "good" / "cost.png").exists()


def test_sweep_2x2_gives_4_runs_with_the_quadratic_scaling(tmp_path, problems):
    out = tmp_path / "out"
    run_mpdopt("batch", problems / "good.toml", "--out", out, "--no-figures", "--jobs", "1",
               "--sweep", "initial.x=1.0,2.0", "--sweep", "parameters.m=1.0,3.0",
               "--set", "solver.max_iter=300", cwd=tmp_path)
    rows = read_rows(out / "batch.csv")
    names = [r["name"] for r in rows]
    assert names == ["good__initial.x=1.0__parameters.m=1.0",
                     "good__initial.x=1.0__parameters.m=3.0",
                     "good__initial.x=2.0__parameters.m=1.0",
                     "good__initial.x=2.0__parameters.m=3.0"]
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == names
    cost = {(r["initial.x"], r["parameters.m"]): float(r["cost"]) for r in rows}
    assert len(set(cost.values())) == 4
    for m in ("1.0", "3.0"):
        assert cost["2.0", m] == pytest.approx(4 * cost["1.0", m], rel=1e-6)
    for row in rows:  # each folder solved its own combination
        summary = json.loads((out / row["name"] / "summary.json").read_text())
        assert summary["parameters"]["m"] == float(row["parameters.m"])
        assert summary["converged"] and summary["cost"] == float(row["cost"])
    doc = json.loads((out / "batch.json").read_text())
    assert doc["runs"][3]["sweep"] == {"initial.x": 2.0, "parameters.m": 3.0}


def test_numpy_sweep_runs_in_lockstep_with_each_run_as_alone(tmp_path, problems):
    """--backend numpy: one batched sweep per round, each run's own result."""
    out = tmp_path / "out"
    run_mpdopt("batch", problems / "good.toml", "--out", out, "--no-figures", "--quiet",
               "--backend", "numpy", "--sweep", "initial.x=1.0,2.0,3.0", cwd=tmp_path)
    rows = read_rows(out / "batch.csv")
    assert [r["status"] for r in rows] == ["converged"] * 3
    for row in rows:
        alone = solve(load_problem(problems / "good.toml", [f"initial.x={row['initial.x']}"]),
                      backend="numpy")
        assert float(row["cost"]) == alone.cost  # the same path to the last bit
        assert int(row["iterations"]) == alone.nit
        summary = json.loads((out / row["name"] / "summary.json").read_text())
        assert summary["backend"] == "numpy"
    cost = [float(r["cost"]) for r in rows]
    assert cost[1] == pytest.approx(4 * cost[0], rel=1e-6)
    assert cost[2] == pytest.approx(9 * cost[0], rel=1e-6)


def test_bad_batches_exit_2_before_running(tmp_path, problems):
    empty = tmp_path / "empty"
    empty.mkdir()
    proc = run_mpdopt("batch", empty, "--out", tmp_path / "o1", cwd=tmp_path, check=False)
    assert proc.returncode == 2 and "no problem files" in proc.stderr
    assert str(empty) in proc.stderr.replace("\n", "")
    proc = run_mpdopt("batch", problems, "--out", tmp_path / "o2", "--sweep",
                      "parameters.m=1,2", cwd=tmp_path, check=False)
    assert proc.returncode == 2 and "one problem file" in proc.stderr
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o2").exists()


def test_dask_cluster_runs_the_batch(tmp_path, problems):
    distributed = pytest.importorskip("dask.distributed")
    out = tmp_path / "out"
    # TCP, not the in-process transport: the command connects from another process.
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  protocol="tcp", dashboard_address=None) as cluster:
        proc = run_mpdopt("batch", problems / "good.toml", problems / "bad.toml", "--out",
                          out, "--no-figures", "--dask", cluster.scheduler_address,
                          cwd=tmp_path, check=False)
    assert proc.returncode == 2, proc.stderr
    good, bad = read_rows(out / "batch.csv")
    assert (good["status"], bad["status"]) == ("converged", "bad-input")
    assert float(good["cost"]) == json.loads((out / "good" / "summary.json").read_text())["cost"]


def test_dask_missing_says_how_to_install(tmp_path, problems):
    shadow = tmp_path / "shadow" / "dask"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text("raise ImportError('no dask here')\n")
    proc = run_mpdopt("batch", problems / "good.toml", "--out", tmp_path / "out", "--dask",
                      "tcp://127.0.0.1:8786", cwd=tmp_path, check=False,
                      env={"PYTHONPATH": str(shadow.parent)})
    assert proc.returncode == 2
    assert "pip install 'mpdopt[dask]'" in proc.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("text,values", [
    ("1,2.5,3", ["1", "2.5", "3"]),
    ("[0, 1],[1, 0]", ["[0, 1]", "[1, 0]"]),
    ("{ tau = 0, w = 1 }, { tau = 1 }", ["{ tau = 0, w = 1 }", "{ tau = 1 }"]),
    ('"a,b",c', ['"a,b"', "c"]),
    ("[[1, 2], [3, 4]]", ["[[1, 2], [3, 4]]"]),
])
def test_sweep_values_split_on_top_level_commas(text, values):
    assert split_values(text) == values


@pytest.mark.parametrize("items,match", [
    (["parameters.m"], "KEY=V1,V2"),
    (["parameters.m=1,,2"], "empty value"),
    (["phases[x].steps=1,2"], "key path"),
    (["parameters.m=1", "parameters.m=2"], "swept twice"),
])
def test_bad_sweeps_are_problem_errors(items, match):
    with pytest.raises(ProblemError, match=match):
        parse_sweeps(items)


def test_run_names_are_safe_and_unique(tmp_path):
    assert safe_name('p__output.dir="a/b c"') == "p__output.dir=_a_b_c"
    assert len(safe_name("x" * 300)) <= 120
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    files = [tmp_path / "a" / "p.toml", tmp_path / "b" / "p.toml"]
    runs = plan_runs(files, tmp_path / "out")
    assert [r.name for r in runs] == ["p", "p-2"]
    runs = plan_runs(files[:1], tmp_path / "out", ["solver.max_iter=5"],
                     [("phases[0].steps", ["10", "20"])])
    assert [r.name for r in runs] == ["p__phases_0_.steps=10", "p__phases_0_.steps=20"]
    assert runs[1].overrides == ("solver.max_iter=5", "phases[0].steps=20")
    with pytest.raises(ProblemError, match="one problem file"):
        plan_runs(files, tmp_path / "out", sweeps=[("parameters.m", ["1"])])

