"""Bad guards and resets through the command line: one message naming the file and
the key path, exit 2, no results folder."""

from __future__ import annotations

import tomllib

import pytest
import yaml
from typer.testing import CliRunner

from mpdopt_cli.cli import app

BASE = """
name = "bad-guard"
states = ["y", "vy"]
controls = ["u"]
[parameters]
e = 0.8
[initial]
y = 1
vy = 0
[[phases]]
name = "fall"
duration = 0.4
steps = 3
duration_bounds = [0.1, 2.0]
guard = "y"
[phases.dynamics]
y = "vy"
vy = "u - 9.81"
[[phases]]
name = "rise"
duration = 0.3
steps = 3
[phases.dynamics]
y = "vy"
vy = "u - 9.81"
[phases.reset]
vy = "-e*vy"
[solver]
backend = "numpy"
"""


def _case(edit):
    data = tomllib.loads(BASE)
    edit(data)
    return data


CASES = {
    "reset on the first phase": (
        lambda d: d["phases"][0].update(reset={"vy": "-vy"}), "phases[0].reset"),
    "guard without duration_bounds": (
        lambda d: d["phases"][0].pop("duration_bounds"), "phases[0].duration_bounds"),
    "optimize_duration = false beside a guard": (
        lambda d: d["phases"][0].update(optimize_duration=False), "phases[0].optimize_duration"),
    "a control in a guard": (
        lambda d: d["phases"][0].update(guard="y - 0.1*u"), "phases[0].guard"),
    "a control in a reset": (
        lambda d: d["phases"][1]["reset"].update(vy="-e*vy + u"), "phases[1].reset.vy"),
    "a control as a reset key": (
        lambda d: d["phases"][1]["reset"].update(u="0"), "phases[1].reset.u"),
    "an unknown state in a reset": (
        lambda d: d["phases"][1]["reset"].update(vx="0"), "phases[1].reset.vx"),
    "an unknown name in a guard": (
        lambda d: d["phases"][0].update(guard="yy"), "phases[0].guard"),
    "an unknown name in a reset": (
        lambda d: d["phases"][1]["reset"].update(vy="-ee*vy"), "phases[1].reset.vy"),
}


@pytest.mark.parametrize("name", list(CASES))
def test_bad_guard_or_reset_is_exit_2_without_folder(name, tmp_path):
    edit, path = CASES[name]
    file = tmp_path / "bad.yaml"  # the same keys as TOML (a writer of YAML is at hand)
    file.write_text(yaml.safe_dump(_case(edit)))
    out = tmp_path / "res"
    result = CliRunner().invoke(app, ["solve", str(file), "--out", str(out), "--quiet"])
    text = result.output
    assert result.exit_code == 2, text
    assert path in text and "bad.yaml" in text, text
    assert "Traceback" not in text
    assert not out.exists()


def test_the_base_file_is_valid(tmp_path):
    file = tmp_path / "ok.yaml"
    file.write_text(yaml.safe_dump(tomllib.loads(BASE)))
    result = CliRunner().invoke(app, ["check", str(file)])
    assert result.exit_code == 0, result.output
