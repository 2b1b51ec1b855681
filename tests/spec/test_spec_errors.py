"""A table of bad problem files: each gives one message, with the key path.

Every case edits the minimal valid problem (conftest.py): ``old`` is replaced
by ``new`` (``old=None`` appends ``new``). The error must name the file, the
key path exactly, and contain the given text.
"""

from __future__ import annotations

import pytest

from mpdopt_cli.errors import ProblemError
from mpdopt_cli.spec import load_problem

DYN = 'v = "-k*x - c*v + u"\n'
DESCRIPTOR = '[phases.descriptor]\nmass_matrix = [["1", "0"], ["0", "1"]]\nrhs = ["v", "u"]\n'

CASES = [
    # (id, old, new, path, text the message must contain)
    ("unknown-top-key", "name =", "phase = 1\nname =", "phase",
     "unknown key 'phase' (did you mean 'phases'?)"),
    ("unknown-cost-key", "Qx =", "Qxx =", "phases[0].cost.Qxx",
     "unknown key 'Qxx' (did you mean 'Qx'?); allowed keys: Qx, Qu, running, terminal"),
    ("unknown-solver-key", None, "[solver]\nmetod = 'cg'\n", "solver.metod",
     "did you mean 'method'?"),
    ("unknown-animation-key", None, "[output.animation]\npoints = { a = [0, 0] }\ncolour = 1\n",
     "output.animation.colour", "allowed keys: points, segments"),
    ("missing-name", 'name = "oscillator"\n', "", "name", "missing required key"),
    ("missing-initial", "[initial]\nx = 1\nv = 0\n", "", "initial", "missing required key"),
    ("missing-duration", "duration = 2.0\n", "", "phases[0].duration", "missing required key"),
    ("zero-duration", "duration = 2.0", "duration = 0", "phases[0].duration", "must be > 0"),
    ("negative-duration", "duration = 2.0", "duration = -1.5", "phases[0].duration",
     "must be > 0"),
    ("nan-duration", "duration = 2.0", "duration = nan", "phases[0].duration", "finite"),
    ("inf-duration", "duration = 2.0", "duration = inf", "phases[0].duration", "finite"),
    ("string-duration", "duration = 2.0", 'duration = "2"', "phases[0].duration",
     'expected a number, got "2"'),
    ("float-steps", "steps = 50", "steps = 2.5", "phases[0].steps", "expected an integer"),
    ("bool-steps", "steps = 50", "steps = true", "phases[0].steps", "expected an integer"),
    ("zero-steps", "steps = 50", "steps = 0", "phases[0].steps", "must be >= 1"),
    ("no-initial-value", "x = 1\nv = 0\n", "x = 1\n", "initial.v",
     "no initial value for state 'v'"),
    ("unknown-initial", "x = 1\nv = 0\n", "x = 1\nv = 0\nvv = 2\n", "initial.vv",
     "unknown state 'vv' (did you mean 'v'?)"),
    ("dynamics-missing-state", DYN, "", "phases[0].dynamics.v", "missing"),
    ("dynamics-unknown-state", DYN, 'vel = "u"\n', "phases[0].dynamics.vel",
     "unknown state 'vel'"),
    ("both-forms", "[phases.cost]", DESCRIPTOR + "[phases.cost]", "phases[0]", "both"),
    ("neither-form", '[phases.dynamics]\nx = "v"\n' + DYN, "", "phases[0]", "neither"),
    ("descriptor-rows", '[phases.dynamics]\nx = "v"\n' + DYN,
     DESCRIPTOR.replace('["1", "0"], ', ""), "phases[0].descriptor.mass_matrix", "2 x 2"),
    ("descriptor-rhs", '[phases.dynamics]\nx = "v"\n' + DYN,
     DESCRIPTOR.replace('["v", "u"]', '["v"]'), "phases[0].descriptor.rhs", "2 entries"),
    ("bool-expression", 'x = "v"', "x = true", "phases[0].dynamics.x",
     "expected a number or an expression string, got true"),
    ("empty-expression", 'x = "v"', 'x = " "', "phases[0].dynamics.x", "may not be empty"),
    ("bool-parameter", "k = 2.0", "k = false", "parameters.k", "got false"),
    ("nan-parameter", "k = 2.0", "k = nan", "parameters.k", "finite"),
    ("reserved-state", 'states = ["x", "v"]', 'states = ["x", "t"]', "states[1]", "reserved"),
    ("keyword-state", 'states = ["x", "v"]', 'states = ["x", "lambda"]', "states[1]",
     "reserved"),
    ("bad-identifier", 'states = ["x", "v"]', 'states = ["x", "2v"]', "states[1]",
     "not an identifier"),
    ("duplicate-state", 'states = ["x", "v"]', 'states = ["x", "v", "x"]', "states[2]",
     "declared twice"),
    ("state-control-clash", 'controls = ["u"]', 'controls = ["x"]', "controls[0]",
     "declared twice"),
    ("reserved-parameter", "k = 2.0", "sin = 2.0\nk = 2.0", "parameters.sin", "reserved"),
    ("parameter-clash", "k = 2.0", "u = 2.0\nk = 2.0", "parameters.u", "declared twice"),
    ("Qx-size", "Qx = [1, 0.5]", "Qx = [1, 2, 3]", "phases[0].cost.Qx",
     "size 2 (one per state); got a list of 3 entries"),
    ("Qx-negative", "Qx = [1, 0.5]", "Qx = [1, -1]", "phases[0].cost.Qx[1]", "negative"),
    ("Qx-asymmetric", "Qx = [1, 0.5]", "Qx = [[1, 2], [0, 1]]", "phases[0].cost.Qx",
     "symmetric"),
    ("Qx-indefinite", "Qx = [1, 0.5]", "Qx = [[1, 2], [2, 1]]", "phases[0].cost.Qx",
     "positive semidefinite; its smallest eigenvalue is -1"),
    ("Qx-string", "Qx = [1, 0.5]", 'Qx = "1"', "phases[0].cost.Qx",
     "expected a number (times the identity)"),
    ("Qx-entry", "Qx = [1, 0.5]", 'Qx = [1, "a"]', "phases[0].cost.Qx[1]",
     "must be a number"),
    ("Qx-ragged", "Qx = [1, 0.5]", "Qx = [[1, 0], [0]]", "phases[0].cost.Qx",
     "row 1 has 1 entry"),
    ("Qu-size", "Qu = 1e-3", "Qu = [1, 1]", "phases[0].cost.Qu", "one per control"),
    ("point-Q-size", None, '[phases.point_constraint]\nf = ["x"]\nQ = [1, 2]\n',
     "phases[0].point_constraint.Q", "one per entry of f"),
    ("point-f-empty", None, "[phases.point_constraint]\nf = []\nQ = 1\n",
     "phases[0].point_constraint.f", "needs at least 1 entry"),
    ("point-Q-missing", None, '[phases.point_constraint]\nf = ["x"]\n',
     "phases[0].point_constraint.Q", "missing required key"),
    ("Qv-not-definite", None, "[smoothing]\nenabled = true\nQv = 0\n", "smoothing.Qv",
     "positive definite"),
    ("smoothing-initial", None, "[smoothing]\ninitial = { uu = 1 }\n", "smoothing.initial.uu",
     "unknown control 'uu' (did you mean 'u'?)"),
    ("smoothing-enabled-type", None, '[smoothing]\nenabled = "yes"\n', "smoothing.enabled",
     "expected true or false"),
    ("bounds-unknown", None, "[bounds]\nw = [0, 1]\n", "bounds.w", "unknown control 'w'"),
    ("bounds-order", None, "[bounds]\nu = [1, 0]\n", "bounds.u", "lower <= upper"),
    ("bounds-length", None, "[bounds]\nu = [1, 2, 3]\n", "bounds.u", "at most 2"),
    ("bounds-short", None, "[bounds]\nu = [1]\n", "bounds.u", "too few entries"),
    ("no-controls", 'controls = ["u"]', "controls = []", "controls",
     "optimize_duration = true"),
    ("bounds-needed", "steps = 50", "steps = 50\noptimize_duration = true",
     "phases[0].duration_bounds", "missing required key"),
    ("bounds-positive", "steps = 50",
     "steps = 50\noptimize_duration = true\nduration_bounds = [0, 3]",
     "phases[0].duration_bounds", "0 < lower <= upper"),
    ("duration-outside", "steps = 50",
     "steps = 50\noptimize_duration = true\nduration_bounds = [0.1, 1]",
     "phases[0].duration", "outside duration_bounds"),
    ("horizon-sum", "name =", "horizon = 3.0\nname =", "horizon",
     "sum to 2.0 s but horizon = 3.0 s"),
    ("horizon-negative", "name =", "horizon = -1.0\nname =", "horizon", "must be > 0"),
    ("time-weight", "name =", "time_weight = -1\nname =", "time_weight", "must be >= 0"),
    ("method", None, '[solver]\nmethod = "gd"\n', "solver.method",
     "expected 'auto', 'ddp', 'lbfgs', 'cg', 'sd' or 'newton-cg'"),
    ("line-search", None, '[solver]\nline_search = "wolf"\n', "solver.line_search",
     "(did you mean 'wolfe'?)"),
    ("max-iter", None, "[solver]\nmax_iter = -1\n", "solver.max_iter", "must be >= 0"),
    ("memory", None, "[solver]\nmemory = 0\n", "solver.memory", "must be >= 1"),
    ("tol", None, "[solver]\ntol = -1e-3\n", "solver.tol", "must be >= 0"),
    ("animation-true", None, "[output]\nanimation = true\n", "output.animation",
     "needs points"),
    ("animation-number", None, "[output]\nanimation = 3\n", "output.animation",
     "expected false or an [output.animation] table"),
    ("animation-point", None, "[output.animation]\npoints = { a = [0, 0, 1] }\n",
     "output.animation.points.a", "at most 2"),
    ("animation-segment", None,
     '[output.animation]\npoints = { a = [0, 0], b = ["x", 0] }\nsegments = [["a", "c"]]\n',
     "output.animation.segments[0][1]", "unknown point 'c'"),
    ("animation-circle", None,
     '[output.animation]\npoints = { tip = [0, 0] }\ncircles = [{ at = "tpi", radius = 1 }]\n',
     "output.animation.circles[0].at", "(did you mean 'tip'?)"),
    ("animation-xlim", None, "[output.animation]\npoints = { a = [0, 0] }\nxlim = [1, 1]\n",
     "output.animation.xlim", "lower < upper"),
    ("name-pattern", 'name = "oscillator"', 'name = "my problem"', "name", "must match"),
    ("name-type", 'name = "oscillator"', "name = 5", "name", "expected a string, got 5"),
    ("states-type", 'states = ["x", "v"]', 'states = "x"', "states", "expected a list"),
    ("smoothing-type", "name =", "smoothing = 3\nname =", "smoothing", "expected a table"),
    ("phases-type", None, "[phases.cost.running]\na = 1\n", "phases[0].cost.running",
     "expected a number or an expression string, got a table"),
    ("duplicate-phase-name", None,
     '[[phases]]\nname = "phase1"\nduration = 1.0\nsteps = 5\n'
     '[phases.dynamics]\nx = "0"\nv = "0"\n', "phases[1].name", "used twice"),
    ("second-phase-neither", None, "[[phases]]\nduration = 1.0\nsteps = 5\n", "phases[1]",
     "neither"),
    ("more-problems", "steps = 50", "steps = 0\nspeed = 3", "phases[0].steps",
     "(and 1 more problem)"),
]


@pytest.mark.parametrize(("old", "new", "path", "needle"),
                         [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_problem_file(write, minimal_toml, old, new, path, needle):
    if old is None:
        text = minimal_toml + "\n" + new
    else:
        assert old in minimal_toml, "the case must edit the fixture"
        text = minimal_toml.replace(old, new, 1)
    file = write(text)
    with pytest.raises(ProblemError) as info:
        load_problem(file)
    err = info.value
    assert err.path == path, str(err)
    assert needle in err.message, str(err)
    assert err.file == str(file)
    assert str(file) in str(err) and f"`{path}`" in str(err)


def test_bad_yaml_value_has_the_same_path(write, minimal_yaml):
    file = write(minimal_yaml.replace("steps: 50", "steps: 2.5"), "p.yaml")
    with pytest.raises(ProblemError) as info:
        load_problem(file)
    assert info.value.path == "phases[0].steps"
    assert "expected an integer, got 2.5" in info.value.message


def test_only_the_first_of_many_problems_is_reported(write, minimal_toml):
    text = minimal_toml.replace("steps = 50", "steps = 0\nfoo = 1\nbar = 2")
    with pytest.raises(ProblemError) as info:
        load_problem(write(text))
    assert info.value.message.endswith("(and 2 more problems)")
