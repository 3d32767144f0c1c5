"""The demo end to end at a tiny size: every stage runs, the report has every table cell."""

import json
import re

import pytest

from xavatar.cli import main
from xavatar.data.synth.config import SynthConfig
from xavatar.demo import MARKER, DemoSettings, run_demo
from xavatar.eval.metrics import PARTS


@pytest.mark.slow
def test_tiny_demo_end_to_end(tmp_path, anny_body):
    out = tmp_path / "demo"
    settings = DemoSettings(
        SynthConfig(train_takes=1, test_takes=1, frames=3, test_frames=2, atlas_size=128),
        steps=4, resolution=96, samples=2000, renders=2, image_size=256,
        overrides={"train.points_per_frame": 400, "train.val_points": 300,
                   "train.normal_points": 20, "train.color_points": 60},
    )  # fmt: skip
    r = run_demo(out, settings)
    text = (out / "report.md").read_text()
    html = (out / "report.html").read_text()
    table = text.split("(layout of X-Avatar Tab. 7)")[1].strip().split("\n\n")[0]
    rows = {line.split("|")[1].strip(): line for line in table.splitlines() if "---" not in line}
    header = rows.pop("Method")
    assert header.count("|") - 1 == 13  # method + 4 metrics × 3 parts
    for method in ("SMPLX+D", "SNARF", "X-Avatar"):
        cells = [c.strip().strip("*") for c in rows[method].split("|")[2:-1]]
        assert len(cells) == 12
        assert all(re.fullmatch(r"\d+\.\d+", c) for c in cells), (method, cells)
        for part in PARTS:  # the table shows the evaluated means
            assert f"{r['means'][method][f'{part}/cd']:.2f}" in rows[method]
        assert f"<td>{method}</td>" in html
    # the three methods were really different runs and every stage left its files
    record = json.loads((out / "runs" / "snarf" / "config.json").read_text())
    assert record["method"] == "snarf" and record["config"]["train"]["part_aware"] is False
    assert record["config"]["train"]["lambda_surface"] == 0
    assert record["config"]["train"]["points_per_frame"] == 400  # the demo's overrides
    assert record["config"]["model"]["condition"] == "pose"
    for method in ("smplx-d", "snarf", "xavatar"):
        assert len(list((out / "pred" / method / "Take1").glob("*_def.ply"))) == 2
        assert (out / "metrics" / f"{method}.json").exists()
    # two frames side by side, each with its face and hand close-ups
    assert len(r["renders"]) == 4 and all((out / p).stat().st_size > 1000 for p in r["renders"])
    assert sum(p.endswith("_face_hand.png") for p in r["renders"]) == 2
    for method in ("SMPLX+D", "SNARF", "X-Avatar"):  # texture metrics for every method
        m = r["means"][method]
        assert 0 < m["all/psnr"] < 100 and -1 <= m["face/ssim"] <= 1
    assert "s/it" in text and "cores" in text and r["timings"]["X-Avatar"]["train_steps"] == 4
    assert {c["claim"] for c in r["claims"]} == {
        f"X-Avatar beats SNARF on {p} CD" for p in ("All", "Hands", "Face")
    } | {"X-Avatar beats SMPLX+D on All CD"}
    # a second run into the same folder refreshes it (the marker says it is ours)
    assert (out / MARKER).exists()


def test_demo_refuses_a_foreign_folder(tmp_path, capsys):
    (tmp_path / "mine.txt").write_text("keep me")
    assert main(["demo", "--out", str(tmp_path), "--quick"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert (tmp_path / "mine.txt").read_text() == "keep me"


def test_baseline_cli(tiny_subject, tmp_path, capsys):
    run = tmp_path / "d"
    assert main(["baseline", "smplx-d", "--data", str(tiny_subject), "--out", str(run)]) == 0
    assert (run / "displacements.npz").exists()
    assert main(["baseline", "smplx-d", "--data", str(tiny_subject), "--out", str(run)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["baseline", "snarf", "--data", str(tmp_path / "nope"), "--out",
                 str(tmp_path / "s")]) == 2  # fmt: skip
    assert "xavatar: error:" in capsys.readouterr().err


@pytest.mark.slow
def test_tiny_rgbd_demo_end_to_end(tmp_path, anny_body):
    """demo --rgbd: X-Avatar and PINA learn from the renders and are measured on the scans,
    in the layout of seed Tab. 9, with the RGB-D orderings checked."""
    out = tmp_path / "demo"
    settings = DemoSettings(
        SynthConfig(train_takes=1, test_takes=1, frames=3, test_frames=2, atlas_size=128,
                    rgbd=True, image_scale=0.3),
        steps=3, resolution=64, samples=1000, renders=1, rgbd=True,
        overrides={"train.points_per_frame": 300, "train.val_points": 200,
                   "train.normal_points": 20, "train.color_points": 60,
                   "train.eikonal_points": 100, "train.free_points": 100},
    )  # fmt: skip
    r = run_demo(out, settings)
    text = (out / "report.md").read_text()
    assert "(layout of X-Avatar Tab. 9)" in text
    assert set(r["means"]) == {"PINA", "X-Avatar"}
    for key in ("snarf", "xavatar"):
        record = json.loads((out / "runs" / key / "config.json").read_text())
        assert record["mode"] == "rgbd" and record["config"]["model"]["geometry"] == "sdf"
        assert (out / "metrics" / f"{key}.json").exists()
    assert {c["claim"] for c in r["claims"]} == {"X-Avatar beats PINA on All CD",
                                                  "X-Avatar beats PINA on Hands CD"}  # fmt: skip
    assert r["timings"]["PINA"]["val_surface_mm"] > 0


def test_the_default_demo_tests_on_the_quick_demos_scans(tmp_path, anny_body):
    """The two demos differ on the train side only (frames per train take), so the default
    demo's test scans are the quick demo's, byte for byte, and "longer training makes
    nothing worse" compares the same frames.  Checked at a tiny size: more train frames
    leave the test scans as they were."""
    import hashlib
    from dataclasses import asdict

    from xavatar.data.synth.subject import synthesize_subject
    from xavatar.demo import DEMO_PRESETS

    quick, default = (asdict(DEMO_PRESETS[k].synth) for k in ("quick", "default"))
    assert {k for k in quick if quick[k] != default[k]} == {"frames"}
    assert quick["noise_mm"] == 0 and quick["holes"] == 0  # no draws from the shared generator

    def test_scans(frames):
        out = tmp_path / f"f{frames}"
        synthesize_subject(out, SynthConfig(train_takes=1, test_takes=1, frames=frames,
                                            test_frames=2, atlas_size=32, skirt=True))  # fmt: skip
        files = sorted((out / "test" / "Take1" / "meshes_pkl").glob("mesh-*.pkl"))
        return [hashlib.sha256(f.read_bytes()).hexdigest() for f in files]

    fewer = test_scans(2)
    assert len(fewer) == 2 and fewer == test_scans(4)


def test_method_overrides_reach_their_method_only():
    """The default demo slows X-Avatar's geometry and skinning (not its texture), leaves its
    hands to the scans prior and SNARF's rates alone, and meshes at 384³ (its RGB-D twin at the
    256³ it was measured at); a setting the method lacks stops the demo instead of being
    dropped."""
    from dataclasses import replace

    from xavatar.demo import demo_settings, method_config
    from xavatar.errors import XAvatarError
    from xavatar.methods import METHODS

    settings = demo_settings(quick=False)
    xa = method_config(METHODS["xavatar"], settings).train
    snarf = method_config(METHODS["snarf"], settings).train
    quick_xa = method_config(METHODS["xavatar"], demo_settings(quick=True)).train
    assert xa.lr == pytest.approx(quick_xa.lr / 4)
    assert xa.lr * xa.texture_lr_scale == pytest.approx(quick_xa.lr * quick_xa.texture_lr_scale)
    assert snarf.lr == quick_xa.lr and xa.lr_final == snarf.lr_final == 0.1  # shared: both
    xa_model = method_config(METHODS["xavatar"], settings).model
    assert xa_model.residual_scale_hands == 0.0  # the hands are the scans prior's
    quick_model = method_config(METHODS["xavatar"], demo_settings(quick=True)).model
    assert quick_model.residual_scale_hands == pytest.approx(0.1)
    assert settings.resolution == 384 and demo_settings(quick=False, rgbd=True).resolution == 256
    assert demo_settings(quick=False, rgbd=True).method_overrides == {}
    bad = replace(settings, method_overrides={"xavatar": {"train.lrr": 1.0}})
    with pytest.raises(XAvatarError, match="train.lrr"):
        method_config(METHODS["xavatar"], bad)
    with pytest.raises(XAvatarError, match="X-Avatar"):  # the display name is no method key
        method_config(METHODS["xavatar"], replace(settings, method_overrides={"X-Avatar": {}}))
    settings.method_overrides["xavatar"]["train.lr"] = 1.0  # a copy: the preset stays
    assert demo_settings(quick=False).method_overrides["xavatar"]["train.lr"] == 2.5e-4
