"""Figures drawn by a second process beside the animation: same files, and a
folder complete whatever happens to that process."""

from __future__ import annotations

import json
import os
import time

import pytest

from tests.report.report_fixtures import ANIMATION, make_result
from mpdopt_cli.report import figures, folder as folder_module, write_results

pytestmark = pytest.mark.skipif(not folder_module._can_fork(),
                                reason="the second process is used on Linux only")


@pytest.fixture(autouse=True)
def _a_core_to_spare(monkeypatch):
    # Whatever else runs on the machine: these tests are about the copy.
    monkeypatch.setattr(folder_module, "_spare_core", lambda: True)


class _Spec:
    def __init__(self, animation):
        self.output = type("Output", (), {"animation": animation})()


def _result():
    return make_result(problem_spec=_Spec(dict(ANIMATION, fps=4)))


def _listing(path):
    return sorted(p.name for p in path.iterdir())


def test_the_same_files_as_drawn_in_one_process(tmp_path, parser, monkeypatch):
    beside = write_results(_result(), tmp_path / "beside")
    monkeypatch.setattr(folder_module, "_can_fork", lambda: False)
    alone = write_results(_result(), tmp_path / "alone")
    names = _listing(alone)
    assert names == _listing(beside)
    assert {"cost.png", "states.png", "controls.png", "animation.gif"} <= set(names)
    for name in names:
        if name.endswith((".png", ".gif")):
            assert (beside / name).read_bytes() == (alone / name).read_bytes(), name


def _in_the_copy(parent: int, act):
    """draw_states that does ``act`` in the second process, draws here."""
    draw = figures.draw_states

    def states(runs, path):
        if os.getpid() != parent:
            act(path)
        return draw(runs, path)

    return states


def _half_written_then(then):
    def act(path):
        # A temporary file as save_figure leaves it when cut off.
        (path.parent / f".{path.name}.0123.tmp").write_bytes(b"\x89PNG")
        then()
    return act


@pytest.mark.parametrize("how", ["dies", "hangs"])
def test_a_failed_second_process_is_made_up_for(tmp_path, parser, monkeypatch, how):
    parent = os.getpid()
    then = (lambda: os._exit(3)) if how == "dies" else (lambda: time.sleep(60))
    monkeypatch.setattr(figures, "draw_states", _in_the_copy(parent, _half_written_then(then)))
    monkeypatch.setattr(folder_module, "BESIDE_TIMEOUT_S", 3.0)
    start = time.monotonic()
    out = write_results(_result(), tmp_path / "out")
    assert time.monotonic() - start < 30.0
    names = _listing(out)
    assert "states.png" in names and "controls.png" in names  # drawn here instead
    assert not [n for n in names if n.startswith(".")]  # nothing half-written left
    assert json.loads((out / "summary.json").read_text()).get("report_errors", []) == []


def test_what_the_second_process_could_not_draw_is_reported(tmp_path, parser, monkeypatch):
    parent = os.getpid()

    def fail(path):
        raise ValueError("no room for this figure")

    monkeypatch.setattr(figures, "draw_states", _in_the_copy(parent, fail))
    warnings = []
    out = write_results(_result(), tmp_path / "out", on_warning=warnings.append)
    errors = json.loads((out / "summary.json").read_text())["report_errors"]
    assert len(errors) == 1 and "ValueError: no room for this figure" in errors[0]
    assert warnings == errors
    assert "cost.png" in _listing(out) and "animation.gif" in _listing(out)


def test_a_bad_animation_table_stops_the_second_process(tmp_path, parser, monkeypatch):
    from mpdopt_cli.errors import ProblemError

    parent = os.getpid()
    monkeypatch.setattr(figures, "draw_states",
                        _in_the_copy(parent, lambda path: time.sleep(60)))
    forked, fork = [], os.fork

    def fork_and_note():
        pid = fork()
        if pid:
            forked.append(pid)
        return pid

    monkeypatch.setattr(os, "fork", fork_and_note)
    start = time.monotonic()
    with pytest.raises(ProblemError):
        write_results(make_result(problem_spec=_Spec(dict(ANIMATION, fps=0))),
                      tmp_path / "out")
    assert time.monotonic() - start < 30.0
    assert list(tmp_path.iterdir()) == []
    assert len(forked) == 1
    with pytest.raises(ChildProcessError):  # the copy was stopped and reaped
        os.waitpid(forked[0], os.WNOHANG)


def test_a_process_that_ignores_its_children_still_gets_their_figures(tmp_path, parser):
    import signal

    before = signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # children reaped by the kernel
    try:
        out = write_results(_result(), tmp_path / "out")
    finally:
        signal.signal(signal.SIGCHLD, before)
    assert {"states.png", "controls.png", "cost.png", "animation.gif"} <= set(_listing(out))


def test_no_second_process_from_a_worker_thread(tmp_path, monkeypatch):
    """A write from a batch's worker thread draws everything itself: no fork
    while other threads solve (a lock held at the fork stays held in a copy)."""
    import threading

    forks = []
    monkeypatch.setattr(os, "fork", lambda: forks.append(1) or (_ for _ in ()).throw(OSError))
    done = []

    def write():
        write_results(_result(), tmp_path / "out")
        done.append(sorted(p.name for p in (tmp_path / "out").iterdir()))

    worker = threading.Thread(target=write)
    worker.start()
    worker.join()
    assert not forks
    assert done and {"states.png", "controls.png", "cost.png", "summary.json"} <= set(done[0])
