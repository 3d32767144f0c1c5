"""What ``animate`` and ``evaluate`` write, and that nothing is replaced without --force (issue 18).

Uses the SMPLX+D baseline on the minimal subject: its run is fitted in seconds and animates
like any other run.
"""

import json

import numpy as np
import pytest

from xavatar.animate.animator import VIDEO_FILE, animate, output_files, write_video
from xavatar.cli import main
from xavatar.errors import XAvatarError
from xavatar.eval.evaluate import evaluate


@pytest.fixture(scope="module")
def smplx_d_run(minimal_subject, tmp_path_factory):
    run = tmp_path_factory.mktemp("smplx_d_run")
    assert main(["baseline", "smplx-d", "--data", str(minimal_subject), "--out", str(run),
                 "--force"]) == 0  # fmt: skip
    return run


def _state(folder):
    return {p.name: (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(folder.iterdir())}


def test_video_is_a_real_mp4_with_every_frame(smplx_d_run, minimal_subject, tmp_path):
    import imageio.v3 as iio

    take = minimal_subject / "test" / "Take1"
    out = tmp_path / "anim"
    s = animate(smplx_d_run, take, out, render=True, video=True)
    assert s["frames"] == 2
    assert sorted(p.name for p in out.iterdir()) == sorted(output_files(2, True, True))
    frames = iio.imread(out / VIDEO_FILE, index=None, plugin="FFMPEG")
    assert frames.shape[0] == 2 and frames.shape[-1] == 3
    png = iio.imread(out / "0001.png")
    assert frames.shape[1:3] == png.shape[:2]
    assert np.abs(frames[1].astype(int) - png[..., :3]).mean() < 8  # H.264 is lossy, not wrong


def test_write_video_frame_count(tmp_path):
    import imageio.v3 as iio

    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(7)]
    write_video(tmp_path / "v.mp4", frames, fps=10)
    assert iio.imread(tmp_path / "v.mp4", index=None, plugin="FFMPEG").shape[:3] == (7, 48, 64)
    assert [p.name for p in tmp_path.iterdir()] == ["v.mp4"]  # no temporary file left


def test_animate_never_overwrites_pngs_or_the_video_without_force(
    smplx_d_run, minimal_subject, tmp_path
):
    take = minimal_subject / "test" / "Take1"
    out = tmp_path / "anim"
    animate(smplx_d_run, take, out, render=True, video=True)
    before = _state(out)
    for render, video, name in ((True, False, "0000.png"), (False, True, VIDEO_FILE)):
        for f in out.glob("*_def.ply"):  # only the PNGs / the video stand in the way now
            f.unlink()
        with pytest.raises(XAvatarError, match=f"{name}.*--force"):
            animate(smplx_d_run, take, out, render=render, video=video)
        assert {k: v for k, v in _state(out).items() if not k.endswith("_def.ply")} == {
            k: v for k, v in before.items() if not k.endswith("_def.ply")
        }
    s = animate(smplx_d_run, take, out, render=True, video=True, force=True)
    assert s["frames"] == 2 and _state(out)[VIDEO_FILE] != before[VIDEO_FILE]


def test_every_picks_frames_and_must_be_positive(smplx_d_run, minimal_subject, tmp_path):
    take = minimal_subject / "test" / "Take1"
    assert animate(smplx_d_run, take, tmp_path / "a", every=2)["frames"] == 1
    for every in (0, -1):
        with pytest.raises(XAvatarError, match="--every must be ≥ 1"):
            animate(smplx_d_run, take, tmp_path / "b", every=every)
    assert not (tmp_path / "b").exists()


@pytest.fixture
def prediction(smplx_d_run, minimal_subject, tmp_path):
    pred = tmp_path / "pred"
    animate(smplx_d_run, minimal_subject / "test" / "Take1", pred / "Take1")
    return pred


def test_evaluate_writes_json_and_npz_and_refuses_to_overwrite(
    prediction, minimal_subject, tmp_path
):
    js = tmp_path / "metrics" / "m.json"
    r = evaluate(prediction, minimal_subject, "test", js, samples=500)
    assert json.loads(js.read_text())["frames"] == r["frames"] == 2
    assert np.load(js.with_suffix(".npz"))["all_cd"].shape == (2,)
    before = _state(js.parent)
    with pytest.raises(XAvatarError, match="m.json exists; pass --force"):
        evaluate(prediction, minimal_subject, "test", js, samples=500)
    js.unlink()
    with pytest.raises(XAvatarError, match="m.npz exists; pass --force"):
        evaluate(prediction, minimal_subject, "test", js, samples=500)
    assert _state(js.parent) == {k: v for k, v in before.items() if k != "m.json"}
    evaluate(prediction, minimal_subject, "test", js, samples=500, force=True)
    assert json.loads(js.read_text())["frames"] == 2  # the JSON is JSON, the npz is beside


def test_evaluate_refuses_a_json_path_that_is_not_json(prediction, minimal_subject, tmp_path):
    for name in ("m.npz", "m", "m.txt"):
        with pytest.raises(XAvatarError, match="must end in .json"):
            evaluate(prediction, minimal_subject, "test", tmp_path / name, samples=500)
    with pytest.raises(XAvatarError, match="--samples must be ≥ 1"):
        evaluate(prediction, minimal_subject, "test", samples=0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pred"]


def test_evaluate_checks_json_writability_before_computing(
    prediction, minimal_subject, tmp_path, monkeypatch
):
    """An unwritable --json fails before the first metric is computed."""
    import xavatar.eval.evaluate as ev

    def no_metrics(*args, **kwargs):
        raise AssertionError("metrics computed before --json was checked")

    monkeypatch.setattr(ev, "frame_metrics", no_metrics)
    (tmp_path / "blocker").write_text("x")
    with pytest.raises(XAvatarError, match="not a folder"):
        evaluate(prediction, minimal_subject, "test", tmp_path / "blocker" / "m.json")
