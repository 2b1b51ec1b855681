"""The results folder never costs the user data, and a finished solve is never lost.

Only a folder that mpdopt wrote is replaced; anything else is bad input,
found before any work.  A figure that cannot be drawn, a full disk, Ctrl-C
or SIGTERM while the folder is written: the solve's data survive.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from mpdopt_cli.commands.solve import run_solve
from mpdopt_cli.errors import MpdoptError, ProblemError
from mpdopt_cli.report import folder as folder_module
from mpdopt_cli.report import read_results, write_results
from mpdopt_cli.report.folder import check_results_folder
from mpdopt_cli.spec import load_problem
from tests.report.report_fixtures import make_result

# A problem small enough that a solve costs nothing; the cost is what matters.
PROBLEM = '''
name = "tiny"
states = ["x", "v"]
controls = ["u"]
[initial]
x = 1
v = 0
[[phases]]
duration = 1.0
steps = 8
[phases.dynamics]
x = "v"
v = "u"
[phases.cost]
Qx = 1
Qu = 0.1
[solver]
backend = "numpy"
'''


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    """A project folder with a problem file in it, as the working folder."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "p.toml").write_text(PROBLEM)
    return tmp_path


@pytest.fixture
def no_solve(monkeypatch):
    """Fail the test if the solver is reached: a path error must come first."""
    from mpdopt_cli import api

    def boom(*args, **kwargs):
        raise AssertionError("the solver ran before the results folder was checked")
    monkeypatch.setattr(api, "prepare", boom)


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


# -- what a results folder may replace ----------------------------------------------------

def test_a_folder_of_the_users_is_never_replaced(workdir, no_solve):
    thesis = workdir / "thesis"
    thesis.mkdir()
    (thesis / "chapter1.tex").write_text("months of work")
    (thesis / "summary.json").write_text("{}")  # even beside a summary.json
    before = _tree(workdir)
    with pytest.raises(ProblemError, match="not an mpdopt results folder.*chapter1.tex"):
        run_solve(Path("p.toml"), out=thesis, quiet=True)
    assert _tree(workdir) == before


@pytest.mark.parametrize("out", [".", "..", "./", "/", "~"])
def test_the_working_folder_its_parents_home_and_root_are_refused(workdir, no_solve, out):
    before = _tree(workdir)
    with pytest.raises(ProblemError, match="working folder|home folder|root"):
        run_solve(Path("p.toml"), out=Path(os.path.expanduser(out)), quiet=True)
    assert _tree(workdir) == before


@pytest.mark.parametrize("value, message", [
    ("../victim", "must not leave the working folder"),
    ("/tmp/victim", "relative path below the working folder"),
    ("~/victim", "relative path below the working folder"),
    (".", "must name a folder below"),
    ("a/../../b", "must not leave the working folder"),
])
def test_a_file_names_only_folders_below_the_working_folder(workdir, value, message):
    (workdir / "p.toml").write_text(PROBLEM + f'[output]\ndir = "{value}"\n')
    with pytest.raises(ProblemError, match=message) as info:
        load_problem(workdir / "p.toml")
    assert "output.dir" in str(info.value) and "p.toml" in str(info.value)


def test_the_cli_refuses_a_users_folder_with_exit_2_and_touches_nothing(workdir):
    victim = workdir / "victim"
    victim.mkdir()
    (victim / "data.csv").write_text("1,2,3\n")
    proc = subprocess.run([str(Path(sys.executable).parent / "mpdopt"), "solve", "p.toml",
                           "--out", "victim", "--quiet"], cwd=workdir, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert "--out" in proc.stderr and "victim" in proc.stderr
    assert (victim / "data.csv").read_text() == "1,2,3\n"
    assert sorted(p.name for p in victim.iterdir()) == ["data.csv"]


@pytest.mark.parametrize("make, out, message", [
    (lambda root: (root / "afile").write_text("x"), "afile", "exists and is not a folder"),
    (lambda root: (root / "afile").write_text("x"), "afile/sub", "is a file"),
    (lambda root: os.symlink(root / "elsewhere", root / "link"), "link", "symbolic link"),
])
def test_bad_paths_are_refused_before_solving(workdir, no_solve, make, out, message):
    (workdir / "elsewhere").mkdir()
    make(workdir)
    with pytest.raises(ProblemError, match=message):
        run_solve(Path("p.toml"), out=Path(out), quiet=True)


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0,
                    reason="permissions do not bind the superuser")
def test_a_read_only_parent_is_refused_before_solving(workdir, no_solve):
    parent = workdir / "ro"
    parent.mkdir()
    parent.chmod(0o555)
    try:
        with pytest.raises(ProblemError, match="no permission"):
            run_solve(Path("p.toml"), out=parent / "res", quiet=True)
    finally:
        parent.chmod(0o755)


def test_check_results_folder_accepts_new_empty_and_own_folders(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert check_results_folder(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
    (tmp_path / "empty").mkdir()
    check_results_folder(tmp_path / "empty")
    own = write_results(make_result(), tmp_path / "own")
    check_results_folder(own)


def test_an_mpdopt_folder_is_replaced_whole(tmp_path):
    target = write_results(make_result(), tmp_path / "out")
    (target / "animation.gif").write_bytes(b"GIF89a from an older run")
    write_results(make_result(), target, figures=False)
    assert sorted(p.name for p in target.iterdir()) == ["summary.json", "trajectory.csv"]
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


# -- a finished solve is never lost --------------------------------------------------------

def test_a_figure_that_fails_keeps_the_data_and_is_reported(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise ValueError(r"Unknown symbol: \frac")
    monkeypatch.setattr(folder_module, "draw_figures", broken)
    seen = []
    folder = write_results(make_result(), tmp_path / "out", on_warning=seen.append)
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["report_errors"] and "frac" in summary["report_errors"][0]
    assert seen == summary["report_errors"]
    back = read_results(folder)
    np.testing.assert_array_equal(back.x, make_result().x)


def test_summary_is_written_once_last_with_final_timings(workdir, monkeypatch):
    calls = []
    real = folder_module.write_summary
    monkeypatch.setattr(folder_module, "write_summary",
                        lambda *a, **k: calls.append(a[1]) or real(*a, **k))
    assert run_solve(Path("p.toml"), out=Path("res"), quiet=True) == 0
    assert len(calls) == 1 and calls[0].parent.name.startswith(".res.tmp-")
    summary = json.loads((workdir / "res" / "summary.json").read_text())
    timings = summary["timings"]
    assert all(timings[k] is not None for k in ("load_s", "compile_s", "solve_s", "write_s"))
    assert summary["wall_time_s"] >= sum(timings.values()) * 0.999


def test_a_full_disk_saves_the_data_elsewhere_and_says_where(workdir, monkeypatch):
    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(folder_module, "write_trajectory", full)
    with pytest.raises(MpdoptError, match="No space left.*saved in") as info:
        run_solve(Path("p.toml"), out=Path("res"), quiet=True)
    spare = Path(str(info.value).rsplit("saved in ", 1)[1])
    assert json.loads((spare / "summary.json").read_text())["problem"] == "tiny"
    assert (spare / "trajectory.csv").read_text().startswith("t,phase,x,v,u")
    assert not (workdir / "res").exists()
    assert [p.name for p in workdir.iterdir()] == ["p.toml"]


def test_ctrl_c_while_writing_finishes_the_folder_then_interrupts(tmp_path, monkeypatch):
    real = folder_module.write_trajectory

    def interrupted(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C in the middle of the write
        return real(*args, **kwargs)
    monkeypatch.setattr(folder_module, "write_trajectory", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_results(make_result(), tmp_path / "out", figures=False)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "summary.json", "trajectory.csv"]
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_sigterm_while_writing_leaves_a_whole_folder_and_no_temporary(tmp_path):
    script = textwrap.dedent(f"""
        import os, signal, sys
        sys.path.insert(0, {str(Path(__file__).resolve().parents[2])!r})
        from tests.report.report_fixtures import make_result
        from mpdopt_cli.report import folder
        real = folder.write_trajectory
        def slow(*a, **k):
            os.kill(os.getpid(), signal.SIGTERM)
            return real(*a, **k)
        folder.write_trajectory = slow
        folder.write_results(make_result(), {str(tmp_path / 'out')!r}, figures=False)
        print("not reached")
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == -signal.SIGTERM, proc.stderr
    assert "not reached" not in proc.stdout
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "summary.json", "trajectory.csv"]
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_temporaries_of_a_killed_write_are_cleaned_by_the_next(tmp_path):
    dead = tmp_path / ".out.tmp-999999999-0123abcd"  # no such process
    dead.mkdir()
    (dead / "trajectory.csv").write_text("half")
    legacy = tmp_path / ".out.old-89abcdef"
    legacy.mkdir()
    os.utime(legacy, (1, 1))  # an hour-old leftover of an earlier version
    live = tmp_path / f".out.tmp-{os.getppid()}-fedcba98"  # a writer still at work
    live.mkdir()
    other = tmp_path / ".other.tmp-999999999-0123abcd"  # another folder's business
    other.mkdir()
    write_results(make_result(), tmp_path / "out", figures=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["out", live.name, other.name])


# -- damaged results folders are one message ------------------------------------------------

def _damage(folder: Path, how: str) -> None:
    summary = json.loads((folder / "summary.json").read_text())
    if how == "states-number":
        summary["states"] = 5
        (folder / "summary.json").write_text(json.dumps(summary))
    elif how == "phases-number":
        summary["phases"] = 5
        (folder / "summary.json").write_text(json.dumps(summary))
    elif how == "header-only":
        head = (folder / "trajectory.csv").read_text().splitlines()[0]
        (folder / "trajectory.csv").write_text(head + "\n")
    elif how == "deep-json":
        (folder / "summary.json").write_text("[" * 100_000 + "]" * 100_000)
    elif how == "huge-cell":
        text = (folder / "trajectory.csv").read_text().splitlines()
        text[1] = "1" * 200_000 + text[1][1:]
        (folder / "trajectory.csv").write_text("\n".join(text) + "\n")
    elif how == "device":
        (folder / "summary.json").unlink()
        os.symlink("/dev/zero", folder / "summary.json")


@pytest.mark.parametrize("how, message", [
    ("states-number", "`states` must be a list"),
    ("phases-number", "`phases` must be a list"),
    ("header-only", "no rows"),
    ("deep-json", "nested too deeply"),
    ("huge-cell", "cannot be read as CSV"),
    ("device", "not a regular file"),
])
def test_a_damaged_folder_is_one_problem_error(tmp_path, how, message):
    folder = write_results(make_result(), tmp_path / "out", figures=False)
    _damage(folder, how)
    with pytest.raises(ProblemError, match=message) as info:
        read_results(folder)
    assert str(folder) in str(info.value)


def test_a_warm_start_with_non_finite_controls_is_refused(workdir):
    assert run_solve(Path("p.toml"), out=Path("first"), quiet=True) == 0
    rows = (workdir / "first" / "trajectory.csv").read_text().splitlines()
    cells = rows[2].split(",")
    cells[-1] = "nan"
    rows[2] = ",".join(cells)
    (workdir / "first" / "trajectory.csv").write_text("\n".join(rows) + "\n")
    with pytest.raises(ProblemError, match="non-finite controls") as info:
        run_solve(Path("p.toml"), out=Path("second"), init=workdir / "first", quiet=True)
    assert "--init" in str(info.value)
    assert not (workdir / "second").exists()
