"""Bad input: one clear message naming the file and key path, exit 2, no folder."""

import pytest

from tests.e2e.test_examples import run_mpdopt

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
steps = 10
[phases.dynamics]
theta = "dtheta"
dtheta = "-g*sin(theta) + tau"
[phases.cost]
Qu = 0.1
'''

CASES = [
    # (replace this, with this, message must contain, key path)
    ('dtheta = "-g*sin(theta) + tau"', 'dtheta = "-g*sin(thetta) + tau"',
     "did you mean 'theta'", "phases[0].dynamics.dtheta"),
    ('dtheta = "-g*sin(theta) + tau"', 'dtheta = "-g*sin(theta + tau"',
     "syntax", "phases[0].dynamics.dtheta"),
    ('dtheta = "-g*sin(theta) + tau"', '''dtheta = "__import__('os').system('touch pwned')"''',
     "may be called", "phases[0].dynamics.dtheta"),
    ('dtheta = "-g*sin(theta) + tau"', 'dtheta = "theta.__class__"',
     "attribute", "phases[0].dynamics.dtheta"),
    ('dtheta = "-g*sin(theta) + tau"', 'dtheta = "(lambda: 1)()"',
     "may be called", "phases[0].dynamics.dtheta"),
    ('dtheta = "-g*sin(theta) + tau"', 'dtheta = "sum(x for x in [1])"',
     "unknown function 'sum'", "phases[0].dynamics.dtheta"),
    ('dtheta = "-g*sin(theta) + tau"', 'dtheta = "lambda: theta"', "lambda",
     "phases[0].dynamics.dtheta"),
    ('dtheta = "-g*sin(theta) + tau"', 'dtheta = "[x for x in (theta,)]"', "comprehension",
     "phases[0].dynamics.dtheta"),
    ("duration = 1.0", "duration = -1.0", "", "phases[0].duration"),
    ("duration = 1.0", "duration = nan", "", "phases[0].duration"),
    ("dtheta = 0\n", "", "no initial value", "initial.dtheta"),
    ("Qu = 0.1", "Quu = 0.1", "did you mean 'Qu'", "phases[0].cost.Quu"),
    ("steps = 10", "steps = 'ten'", "", "phases[0].steps"),
    ("Qu = 0.1", "Qu = [0.1, 0.2]", "", "phases[0].cost.Qu"),
    ("[phases.dynamics]", "[phases.descriptor]\nmass_matrix = [['1','0'],['0','1']]\n"
     "rhs = ['dtheta', 'tau']\n[phases.dynamics]", "", "phases[0]"),
    ('name = "bad"', 'name = "bad name!"', "", "name"),
]


@pytest.mark.parametrize("old,new,message,path", CASES,
                         ids=[c[3] + ":" + (c[2] or c[1][:20]) for c in CASES])
def test_bad_input_exits_2_with_one_message(tmp_path, old, new, message, path):
    assert old in GOOD
    problem = tmp_path / "bad.toml"
    problem.write_text(GOOD.replace(old, new, 1))
    proc = run_mpdopt("solve", problem, "--out", tmp_path / "res", cwd=tmp_path, check=False)
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr
    assert "Traceback" not in err
    assert "bad.toml" in err and f"`{path}`" in err, err
    assert message.lower() in err.lower(), err
    assert not (tmp_path / "res").exists()
    assert not (tmp_path / "pwned").exists()


def test_good_file_solves(tmp_path):
    problem = tmp_path / "good.toml"
    problem.write_text(GOOD)
    run_mpdopt("solve", problem, "--out", tmp_path / "res", "--quiet", "--method", "lbfgs",
               cwd=tmp_path)
    assert (tmp_path / "res" / "summary.json").exists()


def test_set_override_error_names_the_key(tmp_path):
    problem = tmp_path / "good.toml"
    problem.write_text(GOOD)
    proc = run_mpdopt("check", problem, "--set", "phases[3].steps=4", cwd=tmp_path,
                      check=False)
    assert proc.returncode == 2
    assert "phases[3].steps" in proc.stderr


def test_missing_file(tmp_path):
    proc = run_mpdopt("solve", tmp_path / "nope.toml", cwd=tmp_path, check=False)
    assert proc.returncode == 2 and "nope.toml" in proc.stderr


BLOWS_UP = '''
name = "blow"
states = ["x"]
controls = ["u"]
[initial]
x = 1.0
[[phases]]
name = "calm"
duration = 0.5
steps = 10
[phases.dynamics]
x = "-x + u"
[[phases]]
name = "wild"
duration = 2.0
steps = 40
[phases.dynamics]
x = "x**2 + u"
[phases.cost]
Qu = 1
'''


def test_blow_up_is_a_solver_failure_with_partial_results(tmp_path):
    """x' = x² from x(0.5) = e^-0.5 blows up at t = 0.5 + e^0.5 ≈ 2.149 s."""
    problem = tmp_path / "blow.toml"
    problem.write_text(BLOWS_UP)
    # lbfgs: the failure path is the same for every method, and this model
    # is solved nowhere else (ddp would compile its kernels for it alone).
    proc = run_mpdopt("solve", problem, "--out", tmp_path / "res", "--method", "lbfgs",
                      cwd=tmp_path, check=False)
    assert proc.returncode == 1, proc.stderr
    summary = __import__("json").loads((tmp_path / "res" / "summary.json").read_text())
    assert summary["converged"] is False
    assert "phase 'wild'" in summary["message"] and "not finite" in summary["message"]
    t_fail = float(summary["message"].split("from t = ")[1].split(" s")[0])
    assert 2.149 <= t_fail <= 2.149 + 0.2  # within a few RK4 steps after the blow-up
    assert (tmp_path / "res" / "trajectory.csv").exists()
