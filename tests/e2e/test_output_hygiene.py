"""What a problem file says never reaches the terminal or a report raw.

A name or an expression is data: rich markup in it (``[/x]``) is printed, not
parsed; control characters (ESC sequences that set the window title or clear
the screen) are shown as visible escapes; a JUnit report stays well-formed
XML whatever the file holds; mathtext and extreme numbers cannot make a
figure or the animation fail.
"""

import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from mpdopt_cli.console import markup_safe, printable
from mpdopt_cli.report import animation
from mpdopt_cli.report.animation import frame_times, render_animation
from mpdopt_cli.report.figures import draw_figures
from mpdopt_cli.result import PhaseResult
from tests.report.report_fixtures import ANIMATION, make_result
from tests.e2e.test_examples import run_mpdopt

LQ = '''
name = "lq"
states = ["x", "v"]
controls = ["u"]
[parameters]
m = 1.0
[initial]
x = 1.0
v = 0.0
[[phases]]
name = "PHASE"
duration = 1.0
steps = 10
[phases.dynamics]
x = "v"
v = "u/m"
[phases.cost]
Qx = [1.0, 0.1]
Qu = 0.1
[solver]
method = "lbfgs"
max_iter = 200
'''
#: Sets the terminal's title, rings the bell, clears the screen (TOML escapes).
HOSTILE = r"a\u001b]0;TITLE\u0007\u001b[2J\u009bb"
RAW = ("\x1b", "\x07", "\x9b")


def write(tmp_path, name="PHASE", expr="u/m", file="p.toml"):
    path = tmp_path / file
    path.write_text(LQ.replace('"PHASE"', f'"{name}"').replace('"u/m"', f'"{expr}"'))
    return path


def test_printable_makes_every_control_character_visible():
    assert printable("a\x1b]0;t\x07\x1b[2J\x9bb") == r"a\x1b]0;t\x07\x1b[2J\x9bb"
    assert printable("x\ry\bz\x00\x7f") == r"x\x0dy\x08z\x00\x7f"
    assert printable("two\nlines\tand\u202egnp.exe") == r"two\x0alines\x09and\u202egnp.exe"
    assert printable("two\nlines", newlines=True) == "two\nlines"
    assert printable("naïve Φ [s]") == "naïve Φ [s]"  # printable text is kept as it is
    assert markup_safe("[/x] [bold]b") == r"\[/x] \[bold]b"


def test_markup_in_a_phase_name_is_printed_not_parsed(tmp_path):
    path = write(tmp_path, name="[/x] [bold]")
    proc = run_mpdopt("solve", path, "--out", tmp_path / "r", "--backend", "numpy",
                      cwd=tmp_path, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "[/x] [bold]" in proc.stderr and "MarkupError" not in proc.stderr
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["phases"][0]["name"] == "[/x] [bold]"  # the data keeps the name


def test_check_shows_escape_sequences_as_text(tmp_path):
    proc = run_mpdopt("check", write(tmp_path, name=HOSTILE), cwd=tmp_path, check=False)
    assert proc.returncode == 0, proc.stderr
    for char in RAW:
        assert char not in proc.stdout + proc.stderr
    assert r"a\x1b]0;TITLE\x07\x1b[2J\x9bb" in proc.stdout
    assert "t [s]" in proc.stdout  # a column header is not markup either


def test_an_error_message_quoting_the_file_is_escaped(tmp_path):
    proc = run_mpdopt("solve", write(tmp_path, expr=r"u/m\u001b[2Jq"), "--backend", "numpy",
                      cwd=tmp_path, check=False)
    assert proc.returncode == 2
    assert "\x1b" not in proc.stderr and r"u/m\x1b[2Jq" in proc.stderr
    assert "phases[0].dynamics.v" in proc.stderr


def test_junit_stays_well_formed_with_control_characters(tmp_path):
    bad = write(tmp_path, name=HOSTILE, expr=r"u/m\u0001\u001b[2J", file="bad.toml")
    out, junit = tmp_path / "out", tmp_path / "junit.xml"
    proc = run_mpdopt("batch", bad, "--out", out, "--junit", junit, "--jobs", "1",
                      cwd=tmp_path, check=False)
    assert proc.returncode == 2, proc.stderr
    for char in ("\x01", "\x1b"):
        assert char not in proc.stderr
    case = ET.parse(junit).getroot().find("testsuite/testcase")  # parses: well-formed
    error = case.find("error")
    assert error is not None and r"\x01\x1b[2J" in error.get("message")
    # The tables keep the message as it is (JSON escapes it itself).
    record = json.loads((out / "batch.json").read_text())["runs"][0]
    assert "\x01\x1b[2J" in record["message"]


@pytest.mark.parametrize("name", [r"$\frac{$", "$x$ and $", "n" * 5000])
def test_a_phase_name_cannot_make_a_figure_fail(tmp_path, name):
    result = make_result()
    result.phases[0].name = name
    draw_figures([(None, result)], tmp_path)
    (tmp_path / "cmp").mkdir()  # an overlay: the names are legend labels too
    draw_figures([(name, result), (r"$\frac{$", make_result())], tmp_path / "cmp")
    for figure in ("cost.png", "states.png", "controls.png"):
        assert (tmp_path / figure).stat().st_size > 1000
        assert (tmp_path / "cmp" / figure).stat().st_size > 1000


def _huge():
    """The fixture's result with its second phase lasting 1e308 s: its end is inf."""
    base = make_result()
    t = base.t.copy()
    second = base.phase_index == 1
    t[second] = np.append(np.linspace(1.0, 1.7e308, second.sum() - 1), np.inf)
    return make_result(t=t, durations=[1.0, np.inf],
                       phases=[PhaseResult("lift", 0.0, 1.0, 4),
                               PhaseResult("swing", 1.0, float(t[-1]), 5)])


def test_huge_durations_draw_figures(tmp_path):
    result = _huge()
    assert not np.isfinite(result.t[-1])
    written = draw_figures([(None, result)], tmp_path)
    assert all(p.stat().st_size > 1000 for p in written)


def test_frames_are_bounded_whatever_the_fps_and_horizon():
    assert frame_times(np.array([0.0, 3.0]), 20).size == 60  # unchanged below the bound
    assert frame_times(np.array([0.0, 3.0]), 10 ** 30).size == animation.MAX_FRAMES
    assert frame_times(np.array([0.0, 1e308, np.inf]), 20).size == animation.MAX_FRAMES
    assert np.all(np.isfinite(frame_times(np.array([0.0, 1e308, np.inf]), 20)))


@pytest.mark.parametrize("case", ["fps", "duration", "mathtext"])
def test_the_animation_draws_at_the_extremes(tmp_path, monkeypatch, case):
    monkeypatch.setattr(animation, "MAX_FRAMES", 12)  # keeps the test short
    table = dict(ANIMATION, fps=4)  # 12 frames over the fixture's 3 s
    result = make_result()
    if case == "fps":
        table["fps"] = 10 ** 30
    elif case == "duration":
        result = _huge()
    else:
        result.phases[0].name = r"$\frac{$"  # drawn in the time label of every frame
    assert render_animation(result, table, tmp_path / "a.gif") == 12
    assert (tmp_path / "a.gif").stat().st_size > 1000
