"""The command line's layout: one module per command, a version that imports nothing,
and a package that imports, checks and explains itself without numba.

Every command's function and options live in its own module of
``mpdopt_cli.commands``; :mod:`mpdopt_cli.cli` only registers them.  The
commands that never solve (``--help``, ``schema``, ``check``) must run where
numba cannot be imported, as the docs say: that is run here in a fresh
interpreter in which ``import numba`` fails, as it does where numba is not
installed.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest
import typer.main

import mpdopt_cli
from mpdopt_cli import _version
from mpdopt_cli.cli import app

ROOT = Path(__file__).resolve().parents[2]
LQ = ROOT / "problems" / "lq-double-integrator.toml"
COMMANDS = ("solve", "check", "plot", "schema", "batch", "mpc")

# numba made unimportable (ModuleNotFoundError, as when it is not installed),
# then one command run through the real entry point.
WITHOUT_NUMBA = textwrap.dedent("""
    import sys
    sys.modules["numba"] = None
    sys.argv = ["mpdopt"] + sys.argv[1:]
    from mpdopt_cli.launch import main
    main()
""")


def run_without_numba(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", WITHOUT_NUMBA, *args], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "MPDOPT_CACHE_DIR": str(tmp_path / "cache")})


def test_each_command_is_declared_by_its_own_module():
    group = typer.main.get_command(app)
    assert list(group.commands) == list(COMMANDS)  # the order of `mpdopt --help`
    for name, command in group.commands.items():
        assert command.callback.__module__ == f"mpdopt_cli.commands.{name}", name


def test_the_work_of_a_command_is_reached_through_its_module():
    # The functions that do a command's work, as callers import them.
    from mpdopt_cli.commands import _batch, _check, _mpc, _solve
    from mpdopt_cli.commands.batch import plan_runs
    from mpdopt_cli.commands.check import validate
    from mpdopt_cli.commands.mpc import run_mpc_command
    from mpdopt_cli.commands.solve import results_folder, run_solve
    assert (run_solve, results_folder) == (_solve.run_solve, _solve.results_folder)
    assert (validate, plan_runs, run_mpc_command) == (_check.validate, _batch.plan_runs,
                                                      _mpc.run_mpc_command)
    from mpdopt_cli.commands import solve
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        solve.nothing  # noqa: B018


def test_the_version_is_the_projects_and_its_module_imports_nothing():
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    # the distribution takes its version from the module (one source)
    assert "version" in pyproject["project"]["dynamic"]
    assert pyproject["tool"]["setuptools"]["dynamic"]["version"] == {
        "attr": "mpdopt_cli._version.__version__"}
    from importlib.metadata import version
    project = version("mpdopt")
    assert mpdopt_cli.__version__ == _version.__version__ == project
    source = Path(_version.__file__).read_text()
    assert "import" not in source.split('"""', 2)[2]  # after the docstring: no import
    proc = subprocess.run([sys.executable, "-m", "mpdopt_cli.launch", "--version"],
                          capture_output=True, text=True, timeout=300)
    assert (proc.returncode, proc.stdout) == (0, f"mpdopt {project}\n"), proc.stderr


@pytest.mark.parametrize("args", [["--help"], ["schema"], ["check", str(LQ)]], ids=" ".join)
def test_the_commands_that_never_solve_run_without_numba(tmp_path, args):
    proc = run_without_numba(tmp_path, *args)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    if args[0] == "check":
        assert "lq-double-integrator: valid" in proc.stdout


def test_the_package_without_numba_imports_and_says_why_a_solver_does_not():
    code = textwrap.dedent(f"""
        import sys
        sys.modules["numba"] = None
        import mpdopt_cli
        problem = mpdopt_cli.load_problem({str(LQ)!r})
        print(problem.name, mpdopt_cli.__version__)
        try:
            from mpdopt_cli import solve
        except ImportError as exc:
            print(type(exc).__name__, exc, "|", type(exc.__cause__).__name__)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0] == f"lq-double-integrator {mpdopt_cli.__version__}"
    assert lines[1].startswith("ImportError mpdopt_cli.solve needs numba, which is not "
                               "installed"), lines[1]
    assert "pip install numba" in lines[1] and lines[1].endswith("| ModuleNotFoundError")


def test_building_the_command_line_loads_no_commands_work():
    # The declarations only: no module of a command's work, no console (rich),
    # no models (pydantic); each is imported by the command that runs.
    code = ("import sys, mpdopt_cli.cli; print(' '.join(sorted(m for m in sys.modules if "
            "m.startswith(('mpdopt_cli.commands._', 'mpdopt_cli.console', 'mpdopt_cli.spec', "
            "'rich', 'pydantic')))))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == ""
