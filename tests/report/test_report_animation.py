"""animation.gif: frames, timing, the table's errors."""

from __future__ import annotations

import copy
import time

import numpy as np
import pytest
from PIL import Image

from tests.report.report_fixtures import ANIMATION, make_result
from mpdopt_cli.errors import ProblemError
from mpdopt_cli.report import render_animation, write_results
from mpdopt_cli.report.animation import _resample, frame_times, plan_animation


class _Output:
    def __init__(self, animation):
        self.animation = animation


class _Spec:
    def __init__(self, animation):
        self.output = _Output(animation)


def _frames(path):
    with Image.open(path) as img:
        return img.n_frames, img.info.get("duration"), img.size


@pytest.mark.parametrize("fps, frames", [(20, 60), (5, 15)])
def test_gif_has_fps_frames_per_simulated_second(tmp_path, parser, fps, frames):
    table = dict(ANIMATION, fps=fps)
    # The drawing's own CPU time, not the wall clock: on a loaded machine the
    # wall clock counts other processes' work (60 frames take ~2 s of CPU).
    start = time.process_time()
    count = render_animation(make_result(), table, tmp_path / "a.gif")
    elapsed = time.process_time() - start
    assert count == frames  # horizon 3 s
    n, duration, size = _frames(tmp_path / "a.gif")
    assert n == frames and duration == pytest.approx(1000 / fps, abs=10)
    assert size == (400, 320)  # 5 x 4 in at 80 dpi
    assert elapsed < 10.0


def test_write_results_draws_the_gif_when_the_problem_asks(tmp_path, parser):
    folder = write_results(make_result(problem_spec=_Spec(ANIMATION)), tmp_path / "o")
    assert _frames(folder / "animation.gif")[0] == 60
    off = write_results(make_result(problem_spec=_Spec(False)), tmp_path / "p")
    assert not (off / "animation.gif").exists()
    skip = write_results(make_result(problem_spec=_Spec(ANIMATION)), tmp_path / "q",
                         animation=False)
    assert not (skip / "animation.gif").exists()


def test_user_limits_and_no_time_label(tmp_path, parser):
    table = dict(ANIMATION, xlim=[-2, 2], ylim=[-1.5, 1], time_label=False, fps=4)
    assert render_animation(make_result(), table, tmp_path / "b.gif") == 12


def test_frame_times_and_resampling():
    t = np.array([0.0, 0.5, 1.0, 1.0, 2.0])
    tf = frame_times(t, 3)
    assert tf.size == 6 and tf[0] == 0.0 and tf[-1] == 2.0
    assert frame_times(np.array([0.0, 0.01]), 1).size == 2  # at least 2 frames
    # A linear signal is reproduced exactly by linear interpolation.
    values = 3.0 * t - 1.0
    np.testing.assert_allclose(_resample(t, values, tf), 3.0 * tf - 1.0, rtol=0,
                               atol=1e-12)


def test_points_are_evaluated_with_parameters_substituted(parser):
    plan = plan_animation(ANIMATION, ["x1", "x2"], {"L": 0.75})
    t = np.array([0.0, 1.0])
    x = np.array([[0.2, 0.3], [0.4, -1.2]])
    fx, fy = plan.points["tip"]
    np.testing.assert_allclose(fx(t, x), x[:, 0] + 0.75 * np.sin(x[:, 1]), rtol=1e-14)
    np.testing.assert_allclose(fy(t, x), -0.75 * np.cos(x[:, 1]), rtol=1e-14)
    # A number in the table is a constant, one value per node.
    np.testing.assert_array_equal(plan.points["pivot"][1](t, x), [0.0, 0.0])


def _spoilt(edit):
    table = copy.deepcopy(ANIMATION)
    edit(table)
    return table


@pytest.mark.parametrize("edit, path", [
    (lambda a: a["points"].update(tip=["x1 + nope", "0"]), "output.animation.points.tip"),
    (lambda a: a["points"].update(tip=["x1"]), "output.animation.points.tip"),
    (lambda a: a.update(points={}), "output.animation.points"),
    (lambda a: a["segments"].append(["pivot", "hub"]), "output.animation.segments[1]"),
    (lambda a: a["circles"][0].update(at="hub"), "output.animation.circles[0].at"),
    (lambda a: a.update(fps=0), "output.animation.fps"),
    (lambda a: a.update(fps=2.5), "output.animation.fps"),
    (lambda a: a.update(xlim=[1, -1]), "output.animation.xlim"),
    (lambda a: a.update(ground="low"), "output.animation.ground"),
])
def test_table_errors_name_their_key_path(tmp_path, parser, edit, path):
    with pytest.raises(ProblemError) as info:
        render_animation(make_result(), _spoilt(edit), tmp_path / "c.gif")
    assert info.value.path is not None and info.value.path.startswith(path)
    assert info.value.file == "swing.toml"
    assert not (tmp_path / "c.gif").exists()


def test_bad_table_leaves_no_folder(tmp_path, parser):
    spec = _Spec(_spoilt(lambda a: a.update(fps=0)))
    with pytest.raises(ProblemError):
        write_results(make_result(problem_spec=spec), tmp_path / "o")
    assert list(tmp_path.iterdir()) == []


def test_the_problem_files_animation_model_is_accepted(tmp_path, parser):
    models = pytest.importorskip("mpdopt_cli.spec.models")
    table = models.Animation.model_validate(dict(ANIMATION, fps=10))
    assert render_animation(make_result(), table, tmp_path / "m.gif") == 30
    assert _frames(tmp_path / "m.gif")[0] == 30


def _rgb_frames(path):
    with Image.open(path) as img:
        frames = []
        for k in range(img.n_frames):
            img.seek(k)
            frames.append(np.asarray(img.convert("RGB"), dtype=int))
    return frames


def test_frames_move_with_the_trajectory(tmp_path, parser):
    # The points are drawn in red (C3): in every frame the red pixels' mean
    # column follows the mean x of the two points, an affine image of the data.
    result = make_result()
    count = render_animation(result, dict(ANIMATION, fps=5), tmp_path / "a.gif")
    frames = _rgb_frames(tmp_path / "a.gif")
    assert len(frames) == count == 15
    assert all(f.shape == (320, 400, 3) for f in frames)
    tf = frame_times(result.t, 5)
    x1 = _resample(result.t, result.x[:, 0], tf)
    x2 = _resample(result.t, result.x[:, 1], tf)
    expected = x1 + 0.5 * 0.75 * np.sin(x2)  # mean of pivot x1 and tip x1 + L sin x2
    columns = []
    for f in frames:
        red = (f[..., 0] > 150) & (f[..., 1] < 90) & (f[..., 2] < 90)
        assert red.sum() > 20  # both markers are drawn on every frame
        columns.append(np.nonzero(red)[1].mean())
    assert np.corrcoef(columns, expected)[0, 1] > 0.99
    # The still parts (here the title's band) are the same on every frame.
    assert all(np.array_equal(f[:20], frames[0][:20]) for f in frames)
    assert not np.array_equal(frames[0], frames[-1])


def test_a_failed_gif_write_leaves_no_file(tmp_path, parser, monkeypatch):
    from PIL import Image as PILImage

    def broken_save(self, fp, *args, **kwargs):
        with open(fp, "wb") as out:  # a write that dies half-way
            out.write(b"GIF89a")
        raise OSError("disk full")

    monkeypatch.setattr(PILImage.Image, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        render_animation(make_result(), ANIMATION, tmp_path / "a.gif")
    assert list(tmp_path.iterdir()) == []


def test_the_clock_is_written_on_every_frame(tmp_path, parser):
    table = dict(ANIMATION, fps=2, xlim=[-4, 4], ylim=[-2, 4])
    render_animation(make_result(), table, tmp_path / "on.gif")
    render_animation(make_result(), dict(table, time_label=False), tmp_path / "off.gif")
    on, off = _rgb_frames(tmp_path / "on.gif"), _rgb_frames(tmp_path / "off.gif")
    # The clock's corner: the top left of the axes, above anything that moves.
    corner = (slice(30, 60), slice(40, 200))

    def dark(frame):
        return int((frame[corner].sum(axis=2) < 200).sum())

    assert all(dark(f) > 30 for f in on) and all(dark(f) == 0 for f in off)
    assert not np.array_equal(on[0][corner], on[-1][corner])  # the time moves on
