"""The commands that never solve start light, and ``check`` refuses what ``solve`` refuses.

``--help``, ``schema`` and ``check`` must not import numba or matplotlib (their
import alone costs more than these commands may take); that is asserted on
the modules a fresh interpreter holds after the command, never on a wall time.
``check`` compiles nothing with numba, yet refuses every file that ``solve``
refuses before it optimises, with the same message.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from mpdopt_cli.commands.check import validate
from mpdopt_cli.commands.solve import run_solve
from mpdopt_cli.errors import ProblemError

ROOT = Path(__file__).resolve().parents[2]
LQ = ROOT / "problems" / "lq-double-integrator.toml"
CARTPOLE = ROOT / "problems" / "cartpole-swingup.toml"

# Runs the real entry point, then writes the names of the imported modules
# (the command's own output goes where it always goes).
WRAPPER = textwrap.dedent("""
    import json, sys
    listing, sys.argv = sys.argv[1], ["mpdopt"] + sys.argv[2:]
    from mpdopt_cli.launch import main
    try:
        main()
    except SystemExit as stop:
        code = stop.code
    else:
        code = 0
    with open(listing, "w") as fh:
        json.dump({"code": code, "modules": sorted(sys.modules)}, fh)
""")

HEAVY = ("numba", "matplotlib", "llvmlite", "scipy.optimize")


def imported_by(tmp_path: Path, *args: str) -> tuple[int, set[str], str]:
    """Exit code, imported module names, and stdout + stderr of one command."""
    listing = tmp_path / "modules.json"
    proc = subprocess.run([sys.executable, "-c", WRAPPER, str(listing), *args], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "MPDOPT_CACHE_DIR": str(tmp_path / "cache")})
    data = json.loads(listing.read_text())
    return data["code"], set(data["modules"]), proc.stdout + proc.stderr


def heavy(modules: set[str]) -> list[str]:
    return sorted(m for m in HEAVY if m in modules)


@pytest.mark.parametrize("args", [["--help"], ["--version"], ["schema"], ["check", "--help"],
                                  ["solve", "--help"]], ids=" ".join)
def test_commands_that_never_solve_import_no_numba_or_matplotlib(tmp_path, args):
    code, modules, err = imported_by(tmp_path, *args)
    assert code in (0, None), err
    assert heavy(modules) == []
    # none needs a numeric library (the schema is built from the file's models)
    assert [m for m in ("numpy", "sympy", "scipy", "yaml") if m in modules] == []


def test_check_compiles_nothing_with_numba(tmp_path):
    code, modules, err = imported_by(tmp_path, "check", str(LQ))
    assert code in (0, None), err
    assert "lq-double-integrator: valid" in err and "method auto" in err
    assert heavy(modules) == []
    # The model's generated source is cached (the symbolic compile ran); no
    # numba module or machine code was written.
    cached = sorted(p.name for p in (tmp_path / "cache").iterdir())
    assert cached and all(name.startswith("model_") for name in cached), cached
    assert not (tmp_path / "results").exists()  # check writes no results folder


def test_check_of_a_file_with_an_animation_imports_no_matplotlib(tmp_path):
    code, modules, err = imported_by(tmp_path, "check", str(CARTPOLE))
    assert code in (0, None), err
    assert heavy(modules) == []
    assert "PIL" not in modules and "yaml" not in modules  # a TOML file: no YAML parser


def test_the_solve_commands_modules_import_no_scipy_optimizers_or_matplotlib():
    # matplotlib is loaded when the figures are drawn, scipy.optimize never.
    code = ("import sys; import mpdopt_cli.commands.solve, mpdopt_cli.api, "
            "mpdopt_cli.ddp.method; print(sorted(m for m in ('scipy.optimize', "
            "'matplotlib', 'PIL') if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300, check=True)
    assert proc.stdout.strip() == "[]", proc.stdout + proc.stderr


def test_the_result_of_a_minimisation_prints_and_behaves_like_scipys():
    # A local class (importing scipy.optimize costs most of a cached solve's
    # start-up); compared against scipy's own, which the tests may import.
    import numpy as np
    from scipy.optimize import OptimizeResult as Scipy

    from mpdopt_cli.optimize import OptimizeResult

    fields = dict(x=np.linspace(0.0, 1.0, 30), fun=1.5, jac=np.array([np.inf, -np.inf, np.nan]),
                  nit=3, message="converged", success=True, status=0, slack=1.0,
                  gains=[np.zeros((2, 1, 2))], extra={"zz": 1, "fun": 2.0, "con": 3})
    ours = OptimizeResult(fields)
    assert isinstance(ours, dict) and ours.nit == 3 and ours["fun"] == 1.5
    assert repr(ours) == repr(Scipy(fields)) and repr(OptimizeResult()) == "OptimizeResult()"
    ours.step = 0.5
    assert ours["step"] == 0.5 and dir(ours) == sorted(ours)
    del ours.step
    with pytest.raises(AttributeError, match="step"):
        ours.step  # noqa: B018


# --- check refuses what solve refuses, with the same message -----------------------

GOOD = '''
name = "bad"
states = ["theta", "dtheta"]
controls = ["tau"]
[parameters]
g = 9.81
[initial]
theta = 0.1
dtheta = 0
[[phases]]
duration = 1.0
steps = 6
[phases.dynamics]
theta = "dtheta"
dtheta = "-g*sin(theta) + tau"
[phases.cost]
Qu = 0.1
[solver]
max_iter = 3
'''

NO_CONTROLS = (GOOD.replace('controls = ["tau"]', "controls = []").replace(" + tau", "")
               .replace("Qu = 0.1", 'running = "theta**2"')
               .replace("steps = 6", "steps = 6\noptimize_duration = true\n"
                                     "duration_bounds = [0.5, 2.0]")
               .replace("[solver]", '[solver]\nmethod = "ddp"'))

#: One case per check that solve makes after the file has been read (the
#: file's own schema, shared by both, is covered by tests/e2e/test_bad_input.py):
#: the file's text, and what the message says (so each case reaches its check).
AFTER_LOADING = {
    "results folder is a file": (
        GOOD + '[output]\ndir = "afile"\n',
        "exists and is not a folder"),
    "parameter not finite": (GOOD.replace("g = 9.81", 'g = "1/0"'),
                             "division by zero"),
    "singular mass matrix": (
        GOOD.replace('[phases.dynamics]\ntheta = "dtheta"\ndtheta = "-g*sin(theta) + tau"',
                     "[phases.descriptor]\nmass_matrix = [['1', '0'], ['0', '0*theta']]\n"
                     "rhs = ['dtheta', 'tau']"), "mass matrix"),
    "too costly to differentiate": (
        GOOD.replace('-g*sin(theta) + tau"', " * ".join(f"sin(theta + {k}*dtheta)"
                                                         for k in range(40)) + ' + tau"'),
        "too costly to differentiate"),
    "animation names an unknown point": (
        GOOD.replace("[solver]", "[output.animation]\n"
                     "points = { tip = [\"sin(theta)\", \"cos(theta)\"] }\n"
                     "segments = [[\"tip\", \"base\"]]\n[solver]"), "unknown point"),
    "ddp without controls": (NO_CONTROLS, 'method "ddp" does not apply'),
    "initial state outside a state bound": (GOOD + "[state_bounds]\ntheta = [0.5, inf]\n",
                                            "by the initial state"),
}


@pytest.mark.parametrize("case", list(AFTER_LOADING))
def test_check_refuses_what_solve_refuses_with_the_same_message(tmp_path, monkeypatch, case):
    text, says = AFTER_LOADING[case]
    assert text != GOOD
    (tmp_path / "afile").write_text("not a folder")
    path = tmp_path / "bad.toml"
    path.write_text(text)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ProblemError) as by_solve:
        run_solve(path, backend="numpy", quiet=True, figures=False)
    with pytest.raises(ProblemError) as by_check:
        validate(path, [])
    assert says in str(by_solve.value)
    assert str(by_check.value) == str(by_solve.value)
    assert not (tmp_path / "results").exists()


def test_check_command_exits_2_where_ddp_does_not_apply(tmp_path):
    path = tmp_path / "free.toml"
    path.write_text(NO_CONTROLS)
    code, modules, err = imported_by(tmp_path, "check", str(path))
    assert code == 2, err
    assert 'method "ddp" does not apply' in err and "solver.method" in err
    # ddp's module (numba) is loaded to ask it, but nothing is compiled
    assert "Traceback" not in err and "matplotlib" not in modules
    assert not (tmp_path / "cache" / "numba").exists()


@pytest.mark.parametrize("smoothing,bounded,controls,hard", [
    (False, False, True, False), (True, False, True, False), (True, True, True, False),
    (False, True, True, False), (False, False, False, False), (False, False, True, True)])
def test_check_builds_the_layout_a_solve_builds(tmp_path, smoothing, bounded, controls, hard):
    import yaml

    from tests.helpers import problem_dict
    from mpdopt_cli.api import Prepared
    from mpdopt_cli.spec import problem_from_dict

    data = problem_dict(1, smoothing=smoothing, bounded=bounded,
                        optimize_duration=not controls)  # no controls: durations instead
    if not controls:
        data["controls"] = []
        ph = data["phases"][0]
        ph["dynamics"]["w"] = "-a*sin(th) - c*w"
        ph["cost"] = {"running": "th**2"}
        ph["point_constraint"]["f"] = ["th - 0.5", "w + t"]
    if hard:
        data["state_bounds"] = {"th": [-5.0, 5.0]}
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(data))
    prep = Prepared(problem_from_dict(data), backend="numpy")
    _, compiled, layout = validate(path, [])
    assert compiled.key == prep.compiled.key  # the same model (soft part with constraints)
    assert layout.node_controls == prep.layout.node_controls
    assert layout.size == prep.layout.size
    assert (layout.node_terms is None) == (prep.layout.node_terms is None) == (not hard)


# --- Ctrl-C while a command's module loads ------------------------------------------

INTERRUPT_ON_IMPORT = textwrap.dedent("""
    import sys
    module, sys.argv = sys.argv[1], ["mpdopt"] + sys.argv[2:]
    class Interrupt:
        def find_spec(self, name, path=None, target=None):
            if name == module:  # as the signal would, while that module loads
                raise KeyboardInterrupt
    sys.meta_path.insert(0, Interrupt())
    from mpdopt_cli.launch import main
    main()
""")


@pytest.mark.parametrize("module,args", [
    ("typer", ["--help"]),                                # the command line itself
    ("mpdopt_cli.commands.schema", ["schema"]),           # a command's own module
    ("mpdopt_cli.spec", ["schema"]),                      # what it loads when it runs
    ("mpdopt_cli.commands._check", ["check", str(LQ)]),   # the module of a command's work
    ("numpy", ["check", str(LQ)]),                        # what that module loads
])
def test_ctrl_c_while_a_command_loads_is_one_line_and_exit_130(tmp_path, module, args):
    proc = subprocess.run([sys.executable, "-c", INTERRUPT_ON_IMPORT, module, *args],
                          cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 130, proc.stderr
    assert proc.stderr.strip() == "mpdopt: interrupted"
