import csv
import os

import pytest
import torch

from xavatar.cli import main
from xavatar.errors import XAvatarError
from xavatar.train.trainer import load_run, train

SMALL = {"points_per_frame": 600, "normal_points": 40, "color_points": 100, "val_points": 1500,
         "log_every": 1, "rgb_start": 2}  # fmt: skip


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_short_training_lowers_loss_and_improves_held_out_accuracy(tiny_subject, tmp_path):
    out = tmp_path / "run"
    s = train(tiny_subject, out, preset="quick", max_steps=60,
              overrides={**SMALL, "val_every": 60})  # fmt: skip
    rows = _rows(out / "log.csv")
    losses = [float(r["total"]) for r in rows]
    assert sum(losses[-8:]) / 8 < 0.8 * sum(losses[:8]) / 8
    val = _rows(out / "val.csv")
    assert float(val[-1]["occupancy_accuracy"]) > float(val[0]["occupancy_accuracy"]) + 0.01
    assert s["s_per_it"] > 0 and float(rows[-1]["points_per_s"]) > 0
    assert rows[-1]["rgb"] != "nan"  # the colour loss switched on at rgb_start
    avatar, body, spec, step = load_run(out)  # the run folder alone rebuilds the avatar
    assert step == 60 and spec.body == "anny" and spec.method == "xavatar"


def test_resume_continues_from_the_same_step(tiny_subject, tmp_path):
    out = tmp_path / "run"
    train(tiny_subject, out, preset="quick", max_steps=2, overrides={**SMALL, "val_every": 100})
    first = load_run(out)[3]
    s = train(tiny_subject, out, max_steps=4, resume=True)
    assert first == 2 and s["start_step"] == 2 and load_run(out)[3] == 4
    steps = [int(r["step"]) for r in _rows(out / "log.csv")]
    assert steps == [0, 1, 2, 3]
    with pytest.raises(XAvatarError, match="not empty"):
        train(tiny_subject, out, max_steps=1)


def test_training_is_deterministic_with_a_seed(tiny_subject, tmp_path):
    torch.manual_seed(123)  # the global RNG state before the call must not matter
    for name in ("a", "b"):
        train(tiny_subject, tmp_path / name, preset="quick", max_steps=2, seed=5,
              overrides={**SMALL, "val_every": 100})  # fmt: skip
    a, b = (_rows(tmp_path / n / "log.csv") for n in ("a", "b"))
    assert [r["total"] for r in a] == [r["total"] for r in b]


def test_ddp_single_process(tiny_subject, tmp_path, monkeypatch):
    """The DDP path (gloo, world size 1): the same engine a torchrun launch uses."""
    monkeypatch.setenv("MASTER_ADDR", "127.0.0.1")
    monkeypatch.setenv("MASTER_PORT", str(29500 + os.getpid() % 1000))
    torch.distributed.init_process_group("gloo", rank=0, world_size=1)
    try:
        s = train(tiny_subject, tmp_path / "ddp", preset="quick", max_steps=2,
                  overrides={**SMALL, "val_every": 100})  # fmt: skip
        assert s["steps"] == 2 and (tmp_path / "ddp" / "checkpoints" / "last.pt").exists()
    finally:
        torch.distributed.destroy_process_group()


def test_bad_arguments_are_one_line_errors(tiny_subject, tmp_path, capsys):
    cases = [
        (["--data", str(tmp_path / "missing"), "--out", str(tmp_path / "r1")], "does not exist"),
        (
            ["--data", str(tiny_subject), "--out", str(tmp_path / "r2"), "--preset", "huge"],
            "unknown preset",
        ),
        (
            ["--data", str(tiny_subject), "--out", str(tmp_path / "r3"), "--device", "cuda"],
            "no CUDA GPU",
        ),
        (
            ["--data", str(tiny_subject), "--out", str(tmp_path / "r4"), "--mode", "rgbd"],
            "not implemented",
        ),
        (
            ["--data", str(tiny_subject), "--out", str(tmp_path / "r5"), "--resume"],
            "no checkpoints",
        ),
    ]
    if torch.cuda.is_available():
        cases.pop(2)
    for args, needle in cases:
        assert main(["train", *args]) == 2
        err = capsys.readouterr().err.strip()
        assert needle in err and len(err.splitlines()) == 1, err


def test_trains_on_an_smplx_subject_in_the_x_humans_layout(tmp_path, smplx_dir, smplx_body):
    """The X-Humans layout with SMPL-X registrations (the synthetic stand-in model)."""
    import numpy as np

    from xavatar.data.params import params_from_dicts
    from xavatar.data.xhumans import SMPLX_KEYS, ScanMesh, write_params_pkl, write_scan_pkl

    root = tmp_path / "00001"
    np.save(tmp_path / "mean_shape.npy", np.zeros(10, np.float32))
    rng = np.random.default_rng(0)
    for split, n in (("train", 3), ("test", 2)):
        take = root / split / "Take1"
        (take / "meshes_pkl").mkdir(parents=True)
        (take / "SMPLX").mkdir()
        for f in range(1, n + 1):
            d = {k: (rng.normal(size=s) * 0.1).astype(np.float32) for k, s in SMPLX_KEYS.items()}
            d["expression"][:] = 0
            write_params_pkl(take / "SMPLX" / f"mesh-f{f:05d}_smplx.pkl", d)
            v = smplx_body(params_from_dicts([d], smplx_body)).vertices[0].detach().numpy()
            write_scan_pkl(take / "meshes_pkl" / f"mesh-f{f:05d}.pkl",
                           ScanMesh(v, smplx_body.faces.numpy()))  # fmt: skip
    np.save(root / "mean_shape_smplx.npy", np.zeros(10, np.float32))
    (root / "gender.txt").write_text("neutral\n")
    (tmp_path / "SMPLX_NEUTRAL.npz").write_bytes((smplx_dir / "SMPLX_NEUTRAL.npz").read_bytes())
    s = train(root, tmp_path / "run", body="smplx", body_model_dir=tmp_path, preset="quick",
              max_steps=2, overrides={**SMALL, "val_every": 100})  # fmt: skip
    assert s["steps"] == 2 and np.isfinite(s["last_loss"])
    avatar, body, spec, _ = load_run(tmp_path / "run")
    assert body.name == "smplx" and spec.body_model_dir == str(tmp_path)
    # the SMPLX+D baseline on the same subject: scans are the bare body, so no offsets, and the
    # animated test frames reproduce the scans
    from xavatar.animate.animator import animate
    from xavatar.train.displacements import train_displacements

    d = train_displacements(root, tmp_path / "smplx-d", body_model_dir=tmp_path)
    assert d["mean_offset_mm"] < 0.1
    a = animate(tmp_path / "smplx-d", root / "test" / "Take1", tmp_path / "anim")
    assert a["frames"] == 2 and a["method"] == "smplx-d"
    import trimesh

    from xavatar.data.xhumans import read_scan_pkl

    for k in range(2):
        pred = trimesh.load(tmp_path / "anim" / f"{k:04d}_def.ply", process=False).vertices
        scan = read_scan_pkl(root / "test" / "Take1" / "meshes_pkl" / f"mesh-f{k + 1:05d}.pkl")
        assert np.abs(np.asarray(pred) - scan.vertices).max() < 1e-3
    with pytest.raises(XAvatarError, match="needs --body-model-dir"):
        train(root, tmp_path / "run2", body="smplx", max_steps=1)
