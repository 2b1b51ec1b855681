"""The problems of later phase suffixes start from the plant's state, not the file's x0.

In shrinking mode the controller prepares the problem from each later phase
on before the loop.  Building one checks its first phase's constraints that
no decision can change at its start; with the file's initial state there, a
constraint of a LATER phase that x0 violates (but the plant never does in
that phase) was refused as bad input at t = 0.
"""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from mpdopt_cli.cli import app
from mpdopt_cli.mpc import run_mpc
from tests.mpc.mpc_problems import lq_text, write
from tests.mpc.test_mpc_guards import _problem, loop_text

CEILING = 0.9  # the file's y(0) = 1 m is above it; the rebound (about 0.64 m) below

#: The after-bounce phase's path constraint y <= CEILING (inserted before its end point).
AFTER = '[phases.point_constraint]\nf = ["y - yt"]'
CEILING_AFTER = (f'[[phases.path_constraints]]\nname = "ceiling"\nexpr = "y"\n'
                 f'upper = {CEILING}\n' + AFTER)


@pytest.fixture(scope="module")
def guarded():
    text = loop_text("rk4")
    assert text.count(AFTER) == 1
    free = run_mpc(_problem(text), replay=False)
    ceiling = run_mpc(_problem(text.replace(AFTER, CEILING_AFTER)), replay=False)
    return free, ceiling


def test_a_later_phase_bound_that_x0_violates_is_not_refused(guarded):
    free, ceiling = guarded
    assert ceiling.status == 0, ceiling.message
    assert ceiling.switch_kinds == ["guard"]
    tr = ceiling.closed_loop
    after = tr.t > ceiling.switch_times[0]
    assert after.sum() > 5
    assert tr.x[after, 0].max() <= CEILING
    # the bound is inactive in the after-bounce phase: the loop is the one
    # without it (the same crossing, the same end to the solves' tolerance)
    assert ceiling.switch_times == pytest.approx(free.switch_times, abs=1e-6)
    np.testing.assert_allclose(ceiling.x[-1], free.x[-1], rtol=0, atol=1e-4)
    # it is a constraint of the loop: reported, with no violation
    names = [c["name"] for c in ceiling.constraints]
    assert "ceiling" in names
    assert ceiling.constraint_violation <= 1e-6


def test_the_fixed_grid_loop_builds_a_later_phase_from_the_plant(tmp_path):
    # two fixed phases (the loop of loop.py): x <= 0.95 in the second only,
    # which x(0) = 1 violates and the plant, near 0.6 at t = 1 s, does not
    text = lq_text("[mpc]\nsample_time = 0.2\nmax_iter = 50\n", phases=2)
    marker = '[phases.point_constraint]\nf = ["x", "v"]'
    assert text.count(marker) == 1
    text = text.replace(marker, '[[phases.path_constraints]]\nname = "cap"\nexpr = "x"\n'
                        'upper = 0.95\n' + marker)
    from mpdopt_cli.spec import load_problem

    loop = run_mpc(load_problem(write(tmp_path, text)), replay=False)
    assert loop.status == 0, loop.message
    second = loop.t >= 1.0 - 1e-12
    assert second.sum() >= 5 and loop.x[second, 0].max() < 0.95


def test_the_first_phase_bound_that_x0_violates_is_still_bad_input(tmp_path):
    text = loop_text().replace("[phases.dynamics]", '[[phases.path_constraints]]\n'
                               f'name = "ceiling"\nexpr = "y"\nupper = {CEILING}\n'
                               "[phases.dynamics]", 1)
    path = write(tmp_path, text)
    result = CliRunner().invoke(app, ["mpc", str(path), "--out", str(tmp_path / "r")],
                                env={"COLUMNS": "200", "NO_COLOR": "1"})
    words = " ".join(result.output.split())
    assert result.exit_code == 2, result.output
    assert "`phases[0].path_constraints[0]`" in words and "initial state" in words
    assert "p.toml" in words and not (tmp_path / "r").exists()
