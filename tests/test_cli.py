import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from xavatar.body.export import PART_COLORS
from xavatar.body.parts import PartLabel
from xavatar.cli import main


def test_body_export_anny(tmp_path, anny_body, capsys):
    out = tmp_path / "body"
    assert main(["body", "--out", str(out)]) == 0
    mesh = trimesh.load(out / "canonical.ply", process=False)
    labels = np.load(out / "part_labels.npy")
    assert mesh.vertices.shape == (anny_body.num_vertices, 3)
    assert np.allclose(mesh.vertices, anny_body.canonical_vertices.numpy(), atol=1e-6)
    assert labels.shape == (anny_body.num_vertices,)
    colors = np.asarray(mesh.visual.vertex_colors)[:, :3]
    for lab in PartLabel:
        assert (colors[labels == lab] == PART_COLORS[lab]).all()
    weights = np.load(out / "skinning_weights.npy")
    assert weights.shape == (anny_body.num_vertices, 105)
    desc = json.loads((out / "body.json").read_text())
    assert desc["model"] == "anny" and len(desc["bone_names"]) == 105
    assert len(desc["parents"]) == 105 and desc["parents"][0] == -1
    assert {g: len(v["indices"]) for g, v in desc["bone_groups"].items()} == {
        "face": 5, "left_hand": 20, "right_hand": 20, "body": 9, "full": 53}  # fmt: skip
    assert desc["bone_groups"]["face"]["names"] == ["neck02", "head", "jaw", "eye.L", "eye.R"]
    assert sum(v["num_vertices"] for v in desc["part_labels"].values()) == anny_body.num_vertices


def test_body_export_refuses_to_overwrite(tmp_path, anny_body, capsys):
    out = tmp_path / "body"
    assert main(["body", "--out", str(out)]) == 0
    (out / "body.json").write_text("user data")
    capsys.readouterr()
    assert main(["body", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("xavatar: error:") and "--force" in err and "\n" not in err
    assert (out / "body.json").read_text() == "user data"
    assert main(["body", "--out", str(out), "--force"]) == 0
    assert json.loads((out / "body.json").read_text())["model"] == "anny"


def test_body_export_smplx(tmp_path, smplx_dir):
    out = tmp_path / "smplx"
    assert (
        main(["body", "--model", "smplx", "--body-model-dir", str(smplx_dir), "--out", str(out)])
        == 0
    )
    desc = json.loads((out / "body.json").read_text())
    assert desc["model"] == "smplx" and desc["num_vertices"] == 10475
    assert desc["bone_groups"]["face"]["names"] == ["neck", "head", "jaw"]
    assert desc["condition_dim"] == 73


def test_missing_body_model_dir_is_one_line(tmp_path, capsys):
    for args, needle in (
        ([], "needs --body-model-dir"),
        (["--body-model-dir", str(tmp_path / "missing")], "does not exist"),
        (["--body-model-dir", str(tmp_path)], "SMPLX_NEUTRAL.npz"),
    ):
        assert main(["body", "--model", "smplx", "--out", str(tmp_path / "o"), *args]) == 2
        err = capsys.readouterr().err.strip()
        assert needle in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "o").exists()  # nothing written on error


def test_console_script_exit_codes(tmp_path):
    script = shutil.which("xavatar") or str(Path(sys.executable).parent / "xavatar")
    cmd = [script]
    ok = subprocess.run([*cmd, "--help"], capture_output=True, text=True)
    assert ok.returncode == 0 and "body" in ok.stdout
    bad = subprocess.run([*cmd, "body", "--model", "smplx", "--out", str(tmp_path)],
                         capture_output=True, text=True)  # fmt: skip
    assert bad.returncode == 2 and "Traceback" not in bad.stderr


def test_out_below_a_file_is_a_clear_error(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["body", "--out", str(blocker / "sub")]) == 2
    assert "not a folder" in capsys.readouterr().err


def test_demo_refreshes_only_its_own_folder(tmp_path):
    """An earlier demo folder (marker present) is refreshed: the demo's entries go, anything
    else the user put there stays; a foreign non-empty folder is refused."""
    from xavatar.demo import MARKER, _prepare
    from xavatar.errors import XAvatarError

    out = tmp_path / "demo"
    (out / "runs" / "xavatar").mkdir(parents=True)
    (out / "report.md").write_text("old")
    (out / MARKER).write_text("{}")
    (out / "my-notes.txt").write_text("keep")
    _prepare(out, force=False)
    assert not (out / "runs").exists() and not (out / "report.md").exists()
    assert (out / "my-notes.txt").read_text() == "keep"
    other = tmp_path / "theirs"
    other.mkdir()
    (other / "notes.txt").write_text("keep")
    with pytest.raises(XAvatarError, match="not empty"):
        _prepare(other, force=False)
    assert (other / "notes.txt").read_text() == "keep"


def test_train_help_is_generated_from_the_chosen_preset(capsys):
    """Every config field is a flag, and --preset sets the defaults shown."""
    assert main(["train", "--help"]) == 0
    quick = capsys.readouterr().out
    assert "--train.lambda-tv" in quick and "--model.shape-width" in quick
    assert "(default: 128)" in quick.split("--model.shape-width")[1][:200]
    assert main(["train", "--preset", "paper", "--help"]) == 0
    paper = capsys.readouterr().out
    assert "(default: 512)" in paper.split("--model.shape-width")[1][:200]
    assert main(["baseline", "snarf", "--help"]) == 0
    snarf = capsys.readouterr().out
    assert "(default: pose)" in snarf.split("--model.condition")[1][:200]


def test_unknown_commands_and_baselines_are_one_line_errors(capsys):
    for argv, needle in ((["fly"], "unknown command 'fly'"),
                         (["baseline", "scanimate"], "unknown baseline 'scanimate'"),
                         (["baseline", "snarf", "--preset", "huge", "--out", "x"],
                          "unknown preset 'huge'")):  # fmt: skip
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert needle in err and len(err.splitlines()) == 1, err


def test_usage_errors_are_one_line(capsys):
    """tyro's own errors (bad choice, bad number, missing flag) as one line, exit code 2."""
    for argv, needle in ((["train", "--data", "x", "--out", "y", "--mode", "slow"],
                          "invalid choice 'slow' for argument '--mode'"),
                         (["synth", "--out", "y", "--frames", "abc"], "--frames"),
                         (["baseline", "smplx-d", "--out", "y"], "--data"),
                         (["train", "--data", "x", "--out", "y", "--train.lr", "fast"],
                          "--train.lr")):  # fmt: skip
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("xavatar: error:") and needle in err, err
        assert len(err.splitlines()) == 1 and "--help" in err, err


def test_resume_refuses_a_preset(capsys):
    assert main(["train", "--out", "somewhere", "--resume", "--preset", "paper"]) == 2
    err = capsys.readouterr().err.strip()
    assert "leave out --preset" in err and len(err.splitlines()) == 1
