"""What a problem file may cost: every value the later code cannot hold or afford
is one ProblemError naming the file and the key path, raised at once.

Each hostile file is small; the time bounds are generous (a 2-core machine
shared with other work) but far below what the same files cost unbounded
(seconds to minutes, or never returning, and gigabytes of memory).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import pytest

from mpdopt_cli.errors import ProblemError
from mpdopt_cli.spec import load_problem, problem_from_dict
from mpdopt_cli.spec.load import MAX_FILE_BYTES, MAX_NESTING, MAX_YAML_NODES
from mpdopt_cli.spec.models import (MAX_FRAMES, MAX_TRAJECTORY_BYTES, trajectory_bytes)


def _spec_conftest():
    # Loaded by its path: "conftest" names several modules in a session, and
    # which one an import finds depends on the order the folders ran in.
    import importlib.util
    path = Path(__file__).with_name("conftest.py")
    spec = importlib.util.spec_from_file_location("tests_spec_conftest", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_SPEC = _spec_conftest()
MINIMAL_TOML, MINIMAL_YAML = _SPEC.MINIMAL_TOML, _SPEC.MINIMAL_YAML


def refused(path, overrides=(), *, seconds=5.0):
    """The ProblemError of loading ``path``, checked to come within ``seconds``."""
    start = time.perf_counter()
    with pytest.raises(ProblemError) as info:
        load_problem(path, overrides)
    assert time.perf_counter() - start < seconds
    return info.value


# --- numbers beyond what later code holds ---------------------------------------

@pytest.mark.parametrize("old, new, path, words", [
    ("steps = 50", f"steps = {2**63}", "phases[0].steps", "must be <= 10000000"),
    ("steps = 50", "steps = 1000000000", "phases[0].steps", "must be <="),
    ("steps = 50", "steps = 5000000", "phases[0].steps", "GiB"),
    ("Qu = 1e-3", "Qu = 1e-3\n[solver]\nmemory = 1000000000000", "solver.memory",
     "must be <= 1000"),
    ("Qu = 1e-3", "Qu = 1e-3\n[solver]\nmax_iter = " + "1" + "0" * 30, "solver.max_iter",
     "must be <= 1000000000"),
    ("steps = 50", "steps = 50\nname = '" + "a" * 10_000 + "'", "phases[0].name",
     "at most 64"),
])
def test_out_of_range_values_name_the_key(write, old, new, path, words):
    assert old in MINIMAL_TOML
    err = refused(write(MINIMAL_TOML.replace(old, new, 1)))
    assert err.path == path and err.file.endswith("problem.toml")
    assert words in err.message


def test_memory_limit_matches_the_arrays_it_counts(write):
    # 2 states, 1 control: the largest step count that fits is accepted,
    # one more step per phase is not.
    per_step = trajectory_bytes(2, 1, 1, 1, 30) - trajectory_bytes(2, 1, 0, 1, 30)
    fits = (MAX_TRAJECTORY_BYTES - trajectory_bytes(2, 1, 0, 1, 30)) // per_step
    assert trajectory_bytes(2, 1, fits, 1, 30) <= MAX_TRAJECTORY_BYTES
    assert load_problem(write(MINIMAL_TOML.replace("steps = 50", f"steps = {fits}"))
                        ).phases[0].steps == fits
    err = refused(write(MINIMAL_TOML.replace("steps = 50", f"steps = {fits + 1}")))
    assert err.path == "phases[0].steps"


ANIMATED = MINIMAL_TOML + """
[output.animation]
points = { mass = ["x", 0] }
fps = {fps}
"""


def test_fps_and_frame_count_are_bounded(write):
    err = refused(write(ANIMATED.replace("{fps}", "20000")))
    assert err.path == "output.animation.fps" and "<= 100" in err.message
    # 100 fps over a 2 s horizon is 200 frames: fine; over 101 s, too many.
    assert load_problem(write(ANIMATED.replace("{fps}", "100"))).output.animation.fps == 100
    long = ANIMATED.replace("{fps}", "100").replace("duration = 2.0",
                                                    f"duration = {MAX_FRAMES / 100 + 1}")
    err = refused(write(long))
    assert err.path == "output.animation.fps" and "frames" in err.message


# --- the file itself ---------------------------------------------------------------

def test_a_link_to_dev_zero_is_refused_at_once(tmp_path):
    link = tmp_path / "zero.toml"
    link.symlink_to("/dev/zero")
    err = refused(link, seconds=2.0)
    assert "not a regular file" in err.message and err.file == str(link)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no named pipes")
def test_a_pipe_without_writer_does_not_wait(tmp_path):
    fifo = tmp_path / "pipe.toml"
    os.mkfifo(fifo)
    assert "not a regular file" in refused(fifo, seconds=2.0).message


def test_a_file_over_the_size_limit_is_refused(tmp_path):
    big = tmp_path / "big.toml"
    big.write_text(MINIMAL_TOML + "# " + "x" * MAX_FILE_BYTES + "\n")
    err = refused(big)
    assert f"at most {MAX_FILE_BYTES}" in err.message


@pytest.mark.parametrize("name, text", [
    ("deep.toml", MINIMAL_TOML.replace("Qu = 1e-3", "Qu = " + "[" * 3000 + "]" * 3000)),
    ("deep2.toml", MINIMAL_TOML.replace("Qu = 1e-3", "Qu = " + "{a=" * 3000 + "1" + "}" * 3000)),
    ("deep.yaml", MINIMAL_YAML + "extra: " + "[" * 3000 + "]" * 3000 + "\n"),
    ("deep2.yaml", MINIMAL_YAML + "extra: " + "{a: " * 3000 + "1" + "}" * 3000 + "\n"),
    ("just-over.toml", MINIMAL_TOML.replace("Qu = 1e-3", "Qu = " + "[" * MAX_NESTING
                                            + "]" * MAX_NESTING)),
])
def test_deep_nesting_is_one_message(write, name, text):
    err = refused(write(text, name))
    assert "nested too deeply" in err.message and err.file.endswith(name)


def _laughs(levels: int = 9, width: int = 9) -> str:
    """A billion-laughs document: each level lists the one before ``width`` times."""
    lines = [MINIMAL_YAML, "l0: &l0 [" + ", ".join(["'lol'"] * width) + "]"]
    for i in range(1, levels + 1):
        lines.append(f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * width) + "]")
    return "\n".join(lines) + "\n"


def test_yaml_aliases_cannot_expand_to_billions(write):
    text = _laughs()
    assert len(text) < 5000  # 9**9 = 387 million values in under 5 kB
    path = write(text, "laughs.yaml")
    tracemalloc.start()
    try:
        err = refused(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 50 * 2**20
    assert "aliases" in err.message and f"{MAX_YAML_NODES}" in err.message
    assert "line " in err.message


def test_yaml_aliases_of_ordinary_size_still_work(write):
    text = MINIMAL_YAML.replace("    cost:\n      Qx: [1, 0.5]\n      Qu: 1e-3\n",
                                "    cost: &cost\n      Qx: [1, 0.5]\n      Qu: 1e-3\n")
    text += "  - duration: 1.0\n    steps: 10\n    dynamics: {x: v, v: u}\n    cost: *cost\n"
    p = load_problem(write(text, "anchors.yaml"))
    assert p.phases[1].cost.Qx == p.phases[0].cost.Qx == [1.0, 0.5]


def test_a_yaml_node_containing_itself_is_refused(write):
    err = refused(write(MINIMAL_YAML + "extra: &a [1, *a]\n", "loop.yaml"))
    assert "contains it" in err.message or "nested too deeply" in err.message


# --- small things of the file format -------------------------------------------------

@pytest.mark.parametrize("name, text", [("bom.toml", MINIMAL_TOML), ("bom.yaml", MINIMAL_YAML)])
def test_a_utf8_byte_order_mark_is_accepted(tmp_path, name, text):
    path = tmp_path / name
    path.write_bytes(b"\xef\xbb\xbf" + text.encode("utf-8"))
    assert load_problem(path).name == "oscillator"


def test_an_error_in_a_set_value_names_the_option(write):
    path = write(MINIMAL_TOML)
    err = refused(path, ["phases[0].steps=-3"])
    assert err.file == "--set phases[0].steps=-3" and err.path == "phases[0].steps"
    err = refused(path, ["solver.max_iter=99", "phases[0].cost.Qu=[1, 2]"])
    assert err.file == "--set phases[0].cost.Qu=[1, 2]" and err.path == "phases[0].cost.Qu"
    # an error elsewhere in the file is still the file's
    bad = write(MINIMAL_TOML.replace("Qu = 1e-3", "Qu = -1"), "bad.toml")
    err = refused(bad, ["phases[0].steps=10"])
    assert err.file == str(bad) and err.path == "phases[0].cost.Qu"


def test_an_expression_error_in_a_set_value_names_the_option(write):
    from mpdopt_cli.symbolic import build_model
    problem = load_problem(write(MINIMAL_TOML), ["phases[0].dynamics.v=-k*x + uu"])
    with pytest.raises(ProblemError) as info:
        build_model(problem)
    assert info.value.file == "--set phases[0].dynamics.v=-k*x + uu"
    assert info.value.path == "phases[0].dynamics.v" and "did you mean 'u'" in info.value.message


def test_problem_from_dict_bounds_too():
    import tomllib
    doc = tomllib.loads(MINIMAL_TOML.replace("steps = 50", "steps = 100000000000"))
    with pytest.raises(ProblemError) as info:
        problem_from_dict(doc)
    assert info.value.path == "phases[0].steps"


# --- the command line: exit 2, one message ------------------------------------------

MPDOPT = Path(sys.executable).with_name("mpdopt")


@pytest.mark.skipif(not MPDOPT.exists() and shutil.which("mpdopt") is None,
                    reason="the mpdopt command is not installed")
def test_cli_exits_2_naming_the_file_and_the_option(tmp_path):
    exe = str(MPDOPT) if MPDOPT.exists() else shutil.which("mpdopt")
    # (one run: starting the command costs seconds; the file checks above
    # go through the same load_problem)
    good = tmp_path / "good.toml"
    good.write_text(MINIMAL_TOML)
    for args, words in [((good, "--set", "phases[0].steps=0"),
                         ["--set phases[0].steps=0", "`phases[0].steps`"])]:
        proc = subprocess.run([exe, "check", *map(str, args)], cwd=tmp_path, text=True,
                              capture_output=True, timeout=120)
        assert proc.returncode == 2, proc.stderr
        assert "Traceback" not in proc.stderr
        for word in words:
            assert word in proc.stderr, proc.stderr
