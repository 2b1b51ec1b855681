"""The docs come from the models: the README's key table and the schema file."""

import json
from pathlib import Path

from mpdopt_cli.commands.schema import schema_text
from mpdopt_cli.spec import keys_table_markdown

ROOT = Path(__file__).resolve().parents[2]


def test_readme_key_table_is_generated_from_the_models():
    assert keys_table_markdown().rstrip() in (ROOT / "README.md").read_text()


def test_schema_command_matches_the_committed_schema():
    committed = json.loads((ROOT / "schemas" / "problem.schema.json").read_text())
    assert json.loads(schema_text()) == committed


def test_readme_shows_the_two_setup_commands():
    text = (ROOT / "README.md").read_text()
    assert "make demo" in text and "make test" in text
