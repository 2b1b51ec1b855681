"""Loading problem files: the valid fixture, TOML vs YAML, file-level errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mpdopt_cli.errors import ProblemError
from mpdopt_cli.spec import (Phase, Problem, keys_table_markdown, load_problem,
                             problem_from_dict, problem_json_schema)

ROOT = Path(__file__).resolve().parents[2]


def test_minimal_problem_loads_with_defaults(write, minimal_toml):
    path = write(minimal_toml)
    p = load_problem(path)
    assert isinstance(p, Problem) and isinstance(p.phases[0], Phase)
    assert p.source == str(path)
    assert p.states == ["x", "v"] and p.controls == ["u"]
    assert p.parameters == {"k": 2.0, "c": "k/4"}
    assert p.phase_names == ["phase1"]
    assert p.smoothing_enabled is False
    assert p.solver.method == "auto" and p.solver.line_search == "wolfe"
    assert p.solver.max_iter == 1000 and p.solver.tol == 1e-10 and p.solver.gtol == 1e-8
    assert p.solver.memory == 30 and p.solver.backend == "auto"
    assert p.output.dir is None and p.output.animation is False
    assert p.phases[0].cost.Qx == [1.0, 0.5] and p.phases[0].cost.running == 0
    assert p.time_weight == 0.0 and p.horizon is None and p.bounds == {}


def test_toml_and_yaml_give_the_same_model(write, minimal_toml, minimal_yaml):
    a = load_problem(write(minimal_toml, "p.toml"))
    b = load_problem(write(minimal_yaml, "p.yaml"))
    c = load_problem(write(minimal_yaml, "p.yml"))
    assert a.model_dump() == b.model_dump() == c.model_dump()
    # YAML 1.1 would read 1e-3 as a string; our loader reads it as a number.
    assert b.phases[0].cost.Qu == 1e-3


def test_full_problem_with_every_section(write, minimal_toml):
    text = minimal_toml.replace('controls = ["u"]', 'controls = ["u", "w"]') + """
[phases.point_constraint]
f = ["x", "v"]
Q = [[2, 1], [1, 2]]

[[phases]]
name = "second"
duration = 1.0
steps = 10
optimize_duration = true
duration_bounds = [0.5, 1.5]
[phases.descriptor]
mass_matrix = [["1", "0"], ["0", "2"]]
rhs = ["v", "u - w"]

[smoothing]
enabled = true
initial = { u = 0.5 }
Qv = [1e-2, 1e-2]

[bounds]
u = [-inf, 5]
w = [-1, 1]

[output]
dir = "out/here"
[output.animation]
points = { base = [0, 0], tip = ["x", "v"] }
segments = [["base", "tip"]]
circles = [{ at = "tip", radius = 0.1 }]
ground = -1.0
"""
    text = text.replace('name = "oscillator"',
                        'name = "oscillator"\nhorizon = 3.0\ntime_weight = 0.5')
    text = text.replace("Qu = 1e-3", "Qu = [1e-3, 1e-3]")
    p = load_problem(write(text))
    assert p.phase_names == ["phase1", "second"]
    assert p.smoothing_enabled
    assert p.bounds["u"] == (-np.inf, 5.0)
    assert p.output.animation.points["tip"] == ["x", "v"]
    assert p.phases[1].duration_bounds == (0.5, 1.5)


def test_problem_from_dict_has_no_source(minimal_toml):
    import tomllib
    p = problem_from_dict(tomllib.loads(minimal_toml))
    assert p.source is None


@pytest.mark.parametrize(("name", "text", "needle"), [
    ("p.json", "{}", "unknown file type '.json'"),
    ("p.toml", 'name = "a"\nstates = [\n', "TOML syntax error"),
    ("p.toml", 'name = "a"\nname = "b"\n', "line 2"),
    ("p.yaml", "name: a\n  states: [x\n", "YAML syntax error at line"),
    ("p.yaml", "name: a\nname: b\n", "duplicate key 'name'"),
    ("p.yaml", "- 1\n- 2\n", "table of keys"),
    ("p.yaml", "", "table of keys"),
])
def test_file_level_errors_name_the_file(write, name, text, needle):
    path = write(text, name)
    with pytest.raises(ProblemError) as info:
        load_problem(path)
    assert needle in info.value.message
    assert info.value.file == str(path)
    assert str(path) in str(info.value)


def test_missing_file(tmp_path):
    with pytest.raises(ProblemError) as info:
        load_problem(tmp_path / "nope.toml")
    assert info.value.message == "no such file"
    assert info.value.file.endswith("nope.toml")


def test_overrides_apply_before_validation(write, minimal_toml):
    path = write(minimal_toml)
    p = load_problem(path, ["parameters.k=3.5", "phases[0].steps=400", "solver.method=cg"])
    assert p.parameters["k"] == 3.5 and p.phases[0].steps == 400 and p.solver.method == "cg"
    with pytest.raises(ProblemError) as info:
        load_problem(path, ["solver.method=gd"])
    # the value at fault was written on the command line, not in the file
    assert info.value.path == "solver.method" and info.value.file == "--set solver.method=gd"
    with pytest.raises(ProblemError) as info:
        load_problem(path, ["phases[3].steps=4"])
    assert info.value.file == "--set" and info.value.path == "phases[3].steps"


def test_schema_file_is_in_sync():
    on_disk = (ROOT / "schemas" / "problem.schema.json").read_text(encoding="utf-8")
    assert on_disk == json.dumps(problem_json_schema(), indent=2, sort_keys=False) + "\n"


def test_schema_describes_every_field():
    schema = problem_json_schema()
    assert schema["$schema"].startswith("https://json-schema.org/")
    assert schema["additionalProperties"] is False
    assert set(schema["required"]) == {"name", "states", "controls", "initial", "phases"}
    tables = [schema, *schema["$defs"].values()]
    for table in tables:
        for key, prop in table["properties"].items():
            assert prop.get("description"), key


def test_keys_table_lists_every_key_path():
    table = keys_table_markdown()
    lines = table.splitlines()
    assert lines[0] == "| key | type | default | description |"
    for key in ("`phases[].cost.Qx`", "`output.animation.points`", "`solver.memory`",
                "`bounds`", "`phases[].duration_bounds`", "`smoothing.Qv`"):
        assert any(line.startswith(f"| {key} |") for line in lines), key
    # Each row has exactly four cells (a "|" inside a cell would add one).
    assert all(line.replace("\\|", "").count("|") == 5 for line in lines)
