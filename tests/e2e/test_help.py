"""``--help`` of every command keeps every word of its help text.

Help strings name the file's tables in brackets (``[output] dir``,
``[solver] method``); rendered as rich markup those were taken for style tags
and vanished, and flags showed a ``<bool>`` type.  Each command's help is
rendered here in-process and compared with the help strings themselves.
"""

import re

import pytest
import typer.main
from typer.testing import CliRunner

from mpdopt_cli.cli import app

COMMANDS = ["", "solve", "check", "plot", "schema", "batch", "mpc"]


def _help(command: str) -> str:
    args = [command, "--help"] if command else ["--help"]
    result = CliRunner().invoke(app, args, env={"COLUMNS": "200", "NO_COLOR": "1"},
                                terminal_width=200)
    assert result.exit_code == 0, result.output
    return result.output


def _words(text: str) -> list[str]:
    return re.findall(r"\S+", text)


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: c or "mpdopt")
def test_every_help_string_appears_whole(command):
    group = typer.main.get_command(app)
    cmd = group if not command else group.commands[command]
    shown = " ".join(_words(_help(command)))
    for param in cmd.params:
        text = getattr(param, "help", None)
        if text:
            assert " ".join(_words(text)) in shown, (param.name, text)
    assert "<bool>" not in shown


def test_bracketed_table_names_are_shown():
    solve = " ".join(_words(_help("solve")))
    assert "default: [output] dir or results/<name>" in solve
    assert "the file's [solver] method" in solve
    batch = _help("batch")
    assert "--timeout" in batch and "timed out after N s" in " ".join(_words(batch))

