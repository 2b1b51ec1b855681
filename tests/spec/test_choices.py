"""One set of names for methods, backends, line searches and stop rules.

The spec's literals, the command line's checks and the registries that
implement the names must agree: a name the file accepts that no registry
runs would fail late, inside a solve; a registered method the file refuses
could never be chosen.
"""

import typing

import pytest
from typer.testing import CliRunner

from mpdopt_cli import choices
from mpdopt_cli.backends import BACKENDS
from mpdopt_cli.cli import app
from mpdopt_cli.optimize import LINE_SEARCHES, METHODS
from mpdopt_cli.optimize.base import STOPS
from mpdopt_cli.spec.models import Solver


def _literal(field: str) -> tuple[str, ...]:
    return typing.get_args(Solver.model_fields[field].annotation)


def test_spec_literals_are_the_choices():
    assert _literal("method") == choices.METHOD_NAMES
    assert _literal("backend") == choices.BACKEND_NAMES
    assert _literal("line_search") == choices.LINE_SEARCH_NAMES
    assert _literal("stop") == choices.STOP_NAMES


def test_registries_implement_every_choice():
    # "auto" picks among the others; "ddp" is the stagewise Newton method of ddp/method.py
    assert set(choices.METHOD_NAMES) == {"auto", "ddp", *METHODS}
    assert set(choices.BACKEND_NAMES) == {"auto", *BACKENDS}
    assert set(choices.LINE_SEARCH_NAMES) == set(LINE_SEARCHES)
    assert set(choices.STOP_NAMES) == set(STOPS)


def test_check_choice_names_the_option():
    from mpdopt_cli.errors import ProblemError
    assert choices.check_choice("lbfgs", choices.METHOD_NAMES, "--method") == "lbfgs"
    with pytest.raises(ProblemError) as info:
        choices.check_choice("foo", choices.METHOD_NAMES, "--method")
    assert info.value.path == "--method"
    assert "choose one of: auto, ddp, lbfgs" in str(info.value)


@pytest.mark.parametrize("option", ["--method", "--backend"])
def test_batch_refuses_an_unknown_choice_before_any_run(tmp_path, option):
    problem = tmp_path / "p.toml"
    problem.write_text("this file is never read\n")
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["batch", str(problem), "--out", str(out), option, "foo"])
    assert result.exit_code == 2, result.output
    assert option in result.output and "unknown value 'foo'" in result.output
    assert not out.exists()  # nothing ran, nothing was written


def test_reserved_names_are_the_expression_vocabulary():
    from mpdopt_cli.symbolic.functions import CONSTANTS, FUNCTIONS
    assert choices.FUNCTION_NAMES == tuple(FUNCTIONS)
    assert choices.CONSTANT_NAMES == tuple(CONSTANTS)
    assert choices.RESERVED_NAMES == {"t"} | set(FUNCTIONS) | set(CONSTANTS)
