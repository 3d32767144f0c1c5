import csv
import json
import os

import numpy as np
import pytest
import torch

from tests.conftest import small_config
from xavatar.cli import main
from xavatar.errors import XAvatarError
from xavatar.methods import get_method, load_run
from xavatar.run import read_run_record
from xavatar.train.trainer import fit_neural

XAVATAR = get_method("xavatar")


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_short_training_lowers_loss_and_improves_held_out_accuracy(tiny_subject, tmp_path):
    out = tmp_path / "run"
    # from the naked body's prior, so that there is geometry to learn (clothes, hair)
    s = XAVATAR.fit(tiny_subject, out, small_config(train__steps=60, train__val_every=60,
                                                    model__geometry_prior="body"))  # fmt: skip
    rows = _rows(out / "log.csv")
    losses = [float(r["total"]) for r in rows]
    assert sum(losses[-8:]) / 8 < 0.8 * sum(losses[:8]) / 8
    val = _rows(out / "val.csv")
    assert float(val[-1]["occupancy_accuracy"]) > float(val[0]["occupancy_accuracy"]) + 0.01
    assert s["s_per_it"] > 0 and float(rows[-1]["points_per_s"]) > 0
    assert rows[-1]["rgb"] != "nan"  # the colour loss switched on at rgb_start
    model, record = load_run(out)  # the run folder alone rebuilds the avatar
    assert model.step == 60 and record.body.name == "anny" and record.method == "xavatar"


def test_clothed_priors_start_from_the_clothed_body(tiny_subject, tmp_path):
    """The displaced prior (the body plus the clothing offsets fitted to the train scans) and
    the scans prior (the quick preset's: train scans carried into the canonical pose): at
    step 0 their held-out occupancy accuracy beats the naked body's."""
    start = {}
    for prior in ("body", "displaced", "scans"):
        out = tmp_path / prior
        XAVATAR.fit(tiny_subject, out, small_config(train__steps=1, train__val_every=100,
                                                    model__geometry_prior=prior))  # fmt: skip
        start[prior] = float(_rows(out / "val.csv")[0]["occupancy_accuracy"])
    assert start["displaced"] > start["body"] + 0.02, start
    assert start["scans"] > start["body"] + 0.02, start


def test_searched_scan_carry_skins_back_onto_the_scans(tiny_subject, tmp_path, monkeypatch):
    """``prior_carry = "search"`` with a diffused skinning start: the prior's carried scan
    vertices are roots of the initialised deformer — forward-skinned with the frame's bones
    they land back on the scan's vertices (to the search's tolerance), which the
    nearest-vertex carry does not do where the diffused weights differ from the body's."""
    from xavatar.train.displacements import spread_frames
    from xavatar.train.trainer import Trainer

    seen = {}
    search = Trainer._search_prior_surfaces

    def spy(self):
        seen["nearest"] = self.prior_surfaces
        search(self)
        seen["trainer"] = self

    monkeypatch.setattr(Trainer, "_search_prior_surfaces", spy)
    cfg = small_config(train__steps=0, train__val_every=100, train__prior_carry="search",
                       train__prior_scan_frames=2, train__skinning_diffusion=100)  # fmt: skip
    XAVATAR.fit(tiny_subject, tmp_path / "run", cfg)
    t = seen["trainer"]
    frames = {(f.take, f.frame): f for f in t.frames}
    picks = spread_frames(t.subject, 2)
    gaps = {"searched": [], "nearest": []}
    for (take, i), (xc, _), (x0, _) in zip(picks, t.prior_surfaces, seen["nearest"], strict=True):
        f = frames[(take.name, take.frames[i])]
        for name, x in (("searched", xc), ("nearest", x0)):
            with torch.no_grad():
                xd = t.avatar.deformer.forward_skinning(torch.from_numpy(x)[None], f.tfs[None])
            gaps[name].append((xd[0] - torch.from_numpy(f.scan.vertices).float()).norm(dim=-1))
    searched, nearest = torch.cat(gaps["searched"]), torch.cat(gaps["nearest"])
    assert searched.quantile(0.98) < 1e-4, searched.quantile(0.98)
    assert nearest.max() > 10 * searched.quantile(0.98)


def test_level_loss_pulls_the_surface_onto_the_scan(tiny_subject, tmp_path):
    """train.level_points: L1 on the score (in metres) at scan-surface points falls as the
    surface moves onto them; off (0 points) the term is not computed at all."""
    out = tmp_path / "level"
    XAVATAR.fit(tiny_subject, out, small_config(train__steps=30, train__val_every=100,
                                                train__level_points=60, train__warmup_steps=3,
                                                train__lr=2e-3,  # 30 steps: a faster rate
                                                model__geometry_prior="body"))  # fmt: skip
    level = [float(r["level"]) for r in _rows(out / "log.csv")]
    assert all(np.isfinite(level)) and np.mean(level[-6:]) < 0.7 * np.mean(level[:6]), level
    off = tmp_path / "off"
    XAVATAR.fit(tiny_subject, off, small_config(train__steps=1, train__val_every=100,
                                                train__level_points=0))  # fmt: skip
    assert _rows(off / "log.csv")[-1]["level"] == "nan"


def test_resume_continues_exactly(tiny_subject, tmp_path):
    """2×N steps with a resume in the middle log the same losses as 2N uninterrupted steps
    (model, optimiser, torch and numpy RNG states are all in the checkpoint)."""
    config = small_config(train__steps=4)
    XAVATAR.fit(tiny_subject, tmp_path / "straight", config)
    XAVATAR.fit(tiny_subject, tmp_path / "resumed", config, max_steps=2)
    assert load_run(tmp_path / "resumed")[0].step == 2
    s = XAVATAR.fit(None, tmp_path / "resumed", None, resume=True, max_steps=4)
    assert s["start_step"] == 2 and load_run(tmp_path / "resumed")[0].step == 4
    straight, resumed = (_rows(tmp_path / n / "log.csv") for n in ("straight", "resumed"))
    assert [int(r["step"]) for r in resumed] == [0, 1, 2, 3]
    # equal up to float rounding: two fits in one process can differ in the last logged digit
    # (BLAS kernels that depend on memory alignment), while a resume that lost any state
    # (RNG, optimiser moments, schedule) draws other samples and differs at the 1e-2 level
    for a, b in zip(straight, resumed, strict=True):
        for key in ("total", "occ"):
            assert float(a[key]) == pytest.approx(float(b[key]), rel=1e-5, abs=2e-6), (a, b)
    assert read_run_record(tmp_path / "resumed").config["train"]["steps"] == 4
    with pytest.raises(XAvatarError, match="not empty"):
        XAVATAR.fit(tiny_subject, tmp_path / "resumed", config)


def test_resume_refuses_conflicting_settings(tiny_subject, tmp_path):
    out = tmp_path / "run"
    XAVATAR.fit(tiny_subject, out, small_config(train__steps=1), seed=3)
    other = small_config(train__steps=2, train__lambda_tv=0.5)
    with pytest.raises(XAvatarError, match=r"other settings \(train.lambda_tv\)"):
        XAVATAR.fit(None, out, other, resume=True)
    with pytest.raises(XAvatarError, match="--seed 3"):
        XAVATAR.fit(None, out, None, resume=True, seed=4)
    with pytest.raises(XAvatarError, match="trained on"):
        XAVATAR.fit(tmp_path, out, None, resume=True)
    with pytest.raises(XAvatarError, match="is a xavatar run, not snarf"):
        get_method("snarf").fit(None, out, None, resume=True)


def test_training_is_deterministic_with_a_seed(tiny_subject, tmp_path):
    torch.manual_seed(123)  # the global RNG state before the call must not matter
    for name in ("a", "b"):
        XAVATAR.fit(tiny_subject, tmp_path / name, small_config(train__steps=2), seed=5)
    a, b = (_rows(tmp_path / n / "log.csv") for n in ("a", "b"))
    assert [r["total"] for r in a] == [r["total"] for r in b]
    assert read_run_record(tmp_path / "a").seed == 5


def test_config_json_holds_the_resolved_config(tiny_subject, tmp_path):
    out = tmp_path / "run"
    assert main(["train", "--data", str(tiny_subject), "--out", str(out), "--max-steps", "1",
                 "--train.points-per-frame", "300", "--train.val-every", "100",
                 "--train.lambda-tv", "0.25", "--model.broyden-steps", "12",
                 "--seed", "7"]) == 0  # fmt: skip
    meta = json.loads((out / "config.json").read_text())
    assert meta["format"] == "xavatar-run/2" and meta["method"] == "xavatar" and meta["seed"] == 7
    want = XAVATAR.config("quick")
    assert meta["config"]["train"]["lambda_tv"] == 0.25 and meta["config"]["train"]["steps"] == 1
    assert meta["config"]["model"]["broyden_steps"] == 12
    assert meta["config"]["model"]["shape_width"] == want.model.shape_width  # preset default
    assert meta["body"]["name"] == "anny" and len(meta["body"]["shape"]) > 0 and meta["version"]
    # the same losses as TensorBoard scalars (the tensorboard package is a test dependency)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(out / "tensorboard"))
    events.Reload()
    total = events.Scalars("loss/total")
    logged = _rows(out / "log.csv")
    assert [e.step for e in total] == [0] and abs(total[0].value - float(logged[0]["total"])) < 1e-5


def test_ddp_single_process(tiny_subject, tmp_path, monkeypatch):
    """The DDP path (gloo, world size 1): the same engine a torchrun launch uses."""
    monkeypatch.setenv("MASTER_ADDR", "127.0.0.1")
    monkeypatch.setenv("MASTER_PORT", str(29500 + os.getpid() % 1000))
    torch.distributed.init_process_group("gloo", rank=0, world_size=1)
    try:
        s = XAVATAR.fit(tiny_subject, tmp_path / "ddp", small_config(train__steps=2))
        assert s["steps"] == 2 and (tmp_path / "ddp" / "checkpoints" / "last.pt").exists()
    finally:
        torch.distributed.destroy_process_group()


def test_only_rank_zero_writes_the_run_folder(tiny_subject, tmp_path, monkeypatch):
    """A rank-1 process of a DDP job trains but leaves the folder to rank 0."""
    monkeypatch.setenv("MASTER_ADDR", "127.0.0.1")
    monkeypatch.setenv("MASTER_PORT", str(29600 + os.getpid() % 1000))
    monkeypatch.setenv("RANK", "1")
    # a one-process group in which this process calls itself rank 1 of the job
    torch.distributed.init_process_group("gloo", rank=0, world_size=1)
    try:
        s = XAVATAR.fit(tiny_subject, tmp_path / "r1", small_config(train__steps=1))
        assert s["steps"] == 1 and not (tmp_path / "r1").exists()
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
            ["--data", str(tiny_subject), "--out", str(tmp_path / "r4"), "--mode", "depth"],
            "invalid choice 'depth'",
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
    s = XAVATAR.fit(root, tmp_path / "run", small_config(train__steps=2), body="smplx",
                    body_model_dir=tmp_path)  # fmt: skip
    assert s["steps"] == 2 and np.isfinite(s["last_loss"])
    model, record = load_run(tmp_path / "run")
    assert model.body.name == "smplx" and record.body.model_dir == str(tmp_path)
    # the SMPLX+D baseline on the same subject: scans are the bare body, so no offsets, and the
    # animated test frames reproduce the scans
    from xavatar.animate.animator import animate

    d = get_method("smplx-d").fit(root, tmp_path / "smplx-d", body_model_dir=tmp_path)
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
        fit_neural(root, tmp_path / "run2", small_config(), "xavatar", body="smplx", max_steps=1)


def test_deterministic_runs_are_bitwise_equal(tiny_subject, tmp_path):
    threads = torch.get_num_threads()
    config = small_config(train__steps=2, train__deterministic=True)
    for name in ("a", "b"):
        XAVATAR.fit(tiny_subject, tmp_path / name, config, seed=1)
    assert torch.get_num_threads() == threads  # the process's settings are restored
    assert not torch.are_deterministic_algorithms_enabled()
    from xavatar.run import load_checkpoint

    a, b = (load_checkpoint(tmp_path / n)["model"] for n in ("a", "b"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_progress_lines_when_stderr_is_not_a_terminal(tiny_subject, tmp_path, monkeypatch, caplog):
    import logging

    from xavatar import progress

    monkeypatch.setattr(progress, "PROGRESS_SECONDS", 0.0)
    with caplog.at_level(logging.INFO, logger="xavatar"):
        XAVATAR.fit(tiny_subject, tmp_path / "run", small_config(train__steps=2))
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("train ")]
    assert lines[0].startswith("train 1/2 it  ") and "ETA 0:00:" in lines[0], lines
    assert "loss=" in lines[0] and lines[-1].startswith("train 2/2 it")


def test_resumed_logs_drop_rows_written_after_the_checkpoint(tmp_path):
    from xavatar.train.trainer import RunLogger

    (tmp_path / "log.csv").write_text("step,total\n" + "".join(f"{i},0.5\n" for i in range(6)))
    (tmp_path / "val.csv").write_text("step,occupancy_accuracy\n0,0.7\n3,0.8\n5,0.9\n")
    RunLogger(tmp_path, resume_step=3, enabled=True, tensorboard=False).close()
    assert [r["step"] for r in _rows(tmp_path / "log.csv")] == ["0", "1", "2"]
    assert [r["step"] for r in _rows(tmp_path / "val.csv")] == ["0", "3"]


@pytest.mark.slow
def test_a_killed_run_resumes_and_logs_every_step_once(tiny_subject, tmp_path):
    """SIGKILL in the middle of training: --resume loses at most one checkpoint interval and
    log.csv ends with every step exactly once."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    args = ["--data", str(tiny_subject), "--out", str(out), "--max-steps", "12",
            "--train.checkpoint-every", "2", "--train.points-per-frame", "300",
            "--train.normal-points", "20", "--train.color-points", "50",
            "--train.val-every", "100", "--train.log-every", "1"]  # fmt: skip
    cmd = [sys.executable, "-m", "xavatar.cli", "train"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([*cmd, *args], stderr=subprocess.DEVNULL, env=env)
    ckpt = out / "checkpoints" / "last.pt"
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        rows = _rows(out / "log.csv") if (out / "log.csv").exists() else []
        if ckpt.exists() and len(rows) >= 5:  # past the checkpoint at step 2 or 4
            break
        time.sleep(0.2)
    assert proc.poll() is None, "training ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    from xavatar.run import load_checkpoint

    saved = int(load_checkpoint(out)["step"])
    logged = len(_rows(out / "log.csv"))
    assert saved >= 2 and logged - saved <= 2  # at most one interval (2 steps) lost
    assert subprocess.run([*cmd, *args, "--resume"], env=env, capture_output=True).returncode == 0
    steps = [int(r["step"]) for r in _rows(out / "log.csv")]
    assert steps == list(range(12)) and int(load_checkpoint(out)["step"]) == 12


@pytest.mark.parametrize("color_starts", [True, False])
def test_snarf_colour_samples_search_from_the_registration(tiny_subject, anny_body,
                                                           color_starts):  # fmt: skip
    """SNARF's occupancy samples search from all bones (no registration starts); its colour
    samples start from the registration with ``color_registration_starts`` (the quick
    preset), from all bones without it."""
    from xavatar.data.xhumans import Subject
    from xavatar.model.avatar import XAvatar
    from xavatar.train.data import load_frames, sample_batch
    from xavatar.train.losses import BodyPriors
    from xavatar.train.rig import make_rig
    from xavatar.train.trainer import TrainStep

    cfg = small_config("snarf", train__color_registration_starts=color_starts)
    assert not cfg.train.registration_starts and cfg.train.color_points == 100
    avatar = XAvatar(cfg.model, anny_body)
    step = TrainStep(avatar, BodyPriors(anny_body, rig=make_rig(anny_body, cfg.train.rig)),
                     cfg.train)  # fmt: skip
    frames = load_frames(Subject.open(tiny_subject), "train", anny_body)[:2]
    c = cfg.train
    batch = sample_batch(frames, c.points_per_frame, c.sigma, np.random.default_rng(0), False,
                         c.normal_points, c.color_points, c.uniform_fraction, c.uniform_pad,
                         color_by_part=False)  # fmt: skip
    calls, query = [], avatar.query

    def spy(xd, *args, starts=None, **kwargs):
        calls.append((xd.shape[1], starts is not None and bool(torch.isfinite(starts).any())))
        return query(xd, *args, starts=starts, **kwargs)

    avatar.query = spy
    cond = torch.stack([f.cond for f in frames])
    tfs = torch.stack([f.tfs for f in frames])
    terms = step(batch, cond, tfs, step=c.rgb_start)
    assert torch.isfinite(terms["rgb"])
    by_size = dict(calls)
    assert by_size[c.points_per_frame] is False  # occupancy samples: all bones
    assert by_size[c.color_points] is color_starts


def test_lr_decay_is_a_cosine_from_the_warm_up_to_the_final_factor():
    from xavatar.train.trainer import lr_decay

    assert lr_decay(0, 30, 201, 0.1) == 1.0 and lr_decay(30, 30, 201, 0.1) == 1.0
    assert abs(lr_decay(200, 30, 201, 0.1) - 0.1) < 1e-12  # the last step
    assert abs(lr_decay(115, 30, 201, 0.1) - 0.55) < 1e-12  # half way: the mean
    assert lr_decay(500, 30, 201, 0.1) == pytest.approx(0.1)  # a resumed run past the end
    assert all(lr_decay(s, 30, 201, 1.0) == 1.0 for s in (0, 100, 200))  # constant


def test_texture_lr_scale_zero_freezes_only_the_texture_field(tiny_subject, tmp_path):
    """``texture_lr_scale`` puts the colour network and feature grid in their own Adam group:
    at 0 they stay as initialised while the geometry learns (colours on from step 0)."""
    weights = {}
    for steps in (1, 3):
        out = tmp_path / f"run_{steps}"
        XAVATAR.fit(tiny_subject, out, small_config(train__steps=steps, train__val_every=steps,
                                                    train__rgb_start=0,
                                                    train__texture_lr_scale=0.0))  # fmt: skip
        avatar = load_run(out)[0].avatar
        texture = [*avatar.color_net.parameters(), *avatar.color_grid.parameters()]
        weights[steps] = ([p.detach().clone() for p in texture],
                          [p.detach().clone() for p in avatar.shape_net.parameters()])  # fmt: skip
    (tex1, shape1), (tex3, shape3) = weights[1], weights[3]
    assert all(torch.equal(a, b) for a, b in zip(tex1, tex3, strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(shape1, shape3, strict=True))


def test_part_skinning_lr_scale_moves_only_the_body_grid_at_zero(tiny_subject, tmp_path):
    """``part_skinning_lr_scale`` 0 freezes the voxel field's hand and head grids (the body
    grid and the networks keep learning); 1 trains them all."""
    grids = {}
    for scale in (0.0, 1.0):
        for steps in (1, 3):
            out = tmp_path / f"run_{scale}_{steps}"
            XAVATAR.fit(tiny_subject, out, small_config(train__steps=steps,
                                                        train__val_every=steps,
                                                        train__part_skinning_lr_scale=scale))
            model, _ = load_run(out)
            grids[scale, steps] = [p.detach().clone()
                                   for p in model.avatar.deformer.skinning.logits]
    for scale in (0.0, 1.0):
        first, later = grids[scale, 1], grids[scale, 3]
        assert len(first) == 4  # body, both hands, head
        assert not torch.equal(first[0], later[0])  # the body grid learns at either scale
        parts_moved = [not torch.equal(a, b) for a, b in zip(first[1:], later[1:], strict=True)]
        assert all(parts_moved) if scale == 1.0 else not any(parts_moved)


def test_weight_average_is_the_checkpoints_model_and_survives_a_resume(tiny_subject, tmp_path):
    """``weight_average`` d: after step s the average moves toward the raw weights by
    1 − min(d, (1 + s) / (10 + s)); the checkpoint's ``model`` (what animation loads) is the
    average, ``model_raw`` the weights training goes on from, and a resume keeps both."""
    config = small_config(train__steps=2, train__val_every=2, train__weight_average=0.5)
    XAVATAR.fit(tiny_subject, tmp_path / "one", config, max_steps=1)
    XAVATAR.fit(tiny_subject, tmp_path / "two", config)
    one, two = (torch.load(tmp_path / n / "checkpoints/last.pt", weights_only=True)
                for n in ("one", "two"))  # fmt: skip
    names = [n for n, _ in load_run(tmp_path / "two")[0].avatar.named_parameters()]
    decay = min(0.5, 2 / 11)  # step 1
    moved = 0
    for name in names:
        expected = decay * one["model"][name] + (1 - decay) * two["model_raw"][name]
        torch.testing.assert_close(two["model"][name], expected, rtol=1e-4, atol=1e-5)
        moved += not torch.equal(two["model"][name], two["model_raw"][name])
    assert moved > len(names) // 2  # the average is not the raw weights
    loaded = dict(load_run(tmp_path / "two")[0].avatar.named_parameters())
    assert all(torch.equal(loaded[n].detach(), two["model"][n]) for n in names)
    # a resume from step 1 ends where the straight run does
    XAVATAR.fit(None, tmp_path / "one", None, resume=True, max_steps=2)
    resumed = torch.load(tmp_path / "one/checkpoints/last.pt", weights_only=True)
    for name in names:
        for key in ("model", "model_raw"):
            torch.testing.assert_close(resumed[key][name], two[key][name], rtol=1e-4, atol=1e-5)
