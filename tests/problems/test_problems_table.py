"""problems/README.md's results table against what the examples give today.

The table is written by scripts/problems_table.py; its method, J,
iterations and converged columns are deterministic and checked here (J to
7 significant digits: the table prints 8), so a change of an example's
result fails until the table is regenerated.  The solves are the end-to-end
ones of tests/e2e/test_examples.py (their summary.json, kept in the
session's base temporary folder); an example those did not solve in this
session (this file run alone) is solved here.
"""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SPEC = importlib.util.spec_from_file_location("mpdopt_problems_table",
                                              ROOT / "scripts" / "problems_table.py")
table = importlib.util.module_from_spec(SPEC)
# Registered first: dataclasses look their module up in sys.modules.
sys.modules.setdefault("mpdopt_problems_table", table)
SPEC.loader.exec_module(table)

PROBLEMS = sorted((ROOT / "problems").glob("*.toml"))
README = (ROOT / "problems" / "README.md").read_text(encoding="utf-8")
REGENERATE = "regenerate it with `.venv/bin/python scripts/problems_table.py`"


def solved(stem, **changes):
    values = dict(stem=stem, cost=1.2345678901, iterations=12, converged=True, wall_s=1.0,
                  solve_s=0.01, message="converged", method="ddp")
    return table.Outcome(**(values | changes))


def test_every_example_has_one_row_and_every_row_an_example():
    rows = table.parse_table(README)
    assert set(rows) == {p.stem for p in PROBLEMS}, REGENERATE
    body = README.split(table.START, 1)[1].split(table.END, 1)[0]
    assert all(body.count(f"`{p.name}`") == 1 for p in PROBLEMS)


def test_table_round_trip_and_the_checked_columns():
    outcomes = [solved("a"), solved("b", cost=None, iterations=None, converged=False,
                                    wall_s=None, solve_s=None, message="bad | input")]
    text = table.replace_between_markers("intro\n", table.table(outcomes, {"a": "shows a"}))
    rows = table.parse_table(text)
    assert rows == {"a": {"cost": 1.2345679, "iterations": 12, "method": "ddp",
                          "converged": True},
                    "b": {"cost": None, "iterations": None, "method": "", "converged": False}}
    assert table.mismatches(rows["a"], outcomes[0]) == []  # J rounded to 8 digits
    assert table.mismatches(rows["b"], outcomes[1]) == []
    # each deterministic column is compared
    for change in ({"iterations": 13}, {"method": "lbfgs"}, {"converged": False},
                   {"cost": 1.2345678901 * (1 + 3e-7)}, {"cost": None}):
        (found,) = table.mismatches(rows["a"], solved("a", **change))
        assert found.startswith("a: ")
    assert table.mismatches(None, outcomes[0]) == ["a: no row in the table"]


def test_a_table_of_another_format_is_refused():
    with pytest.raises(ValueError, match="header"):
        table.parse_table(f"{table.START}\n| file | J |\n|---|---|\n{table.END}\n")
    with pytest.raises(ValueError, match="block"):
        table.parse_table("no markers\n")


@pytest.mark.slow
@pytest.mark.parametrize("path", PROBLEMS, ids=[p.stem for p in PROBLEMS])
def test_row_is_what_the_example_gives(path, tmp_path, tmp_path_factory):
    summary = tmp_path_factory.getbasetemp() / "examples" / path.stem / "summary.json"
    examples = sys.modules.get("test_examples")  # tests/e2e/test_examples.py, if collected
    background = getattr(examples, "BACKGROUND", None)
    if background is not None and background.covers(path):
        background.result(path)  # its solve, made beside the session (see tests/conftest.py)
    if summary.is_file():  # written by tests/e2e/test_examples.py in this session
        outcome = table.outcome_of(path.stem, json.loads(summary.read_text()))
    else:
        outcome = table.solve(table.mpdopt_command(), path, tmp_path / "res")
    assert outcome.cost is not None, outcome.message
    found = table.mismatches(table.parse_table(README).get(path.stem), outcome)
    assert found == [], f"problems/README.md's table is stale; {REGENERATE}:\n" + "\n".join(found)
