"""Joint pose optimisation (``train.optimize_poses``, seed §5.6): gradients reach the per-frame
offsets through the deformer, clean registrations do not drift, a resume restores the offsets
exactly, the refined parameters land in the run folder in the subject's format."""

import csv
from dataclasses import replace

import numpy as np
import pytest
import torch

from tests.conftest import small_config
from xavatar.body.base import BodyParams
from xavatar.data.params import anny_sizes, params_from_dicts, read_take_params
from xavatar.data.subject_body import open_subject_body
from xavatar.data.synth.config import SynthConfig
from xavatar.data.synth.subject import synthesize_subject
from xavatar.data.xhumans import Subject, read_params_pkl
from xavatar.errors import XAvatarError
from xavatar.methods import get_method
from xavatar.model.avatar import XAvatar
from xavatar.train import losses as L
from xavatar.train.data import load_frames, sample_batch
from xavatar.train.init import initialise
from xavatar.train.poses import PoseOffsets, pose_errors, refined_take
from xavatar.train.trainer import TrainStep, fit_neural

XAVATAR = get_method("xavatar")
NOISE_DEG = 3.0


def _synth(root, noise):
    cfg = SynthConfig(minimal=True, train_takes=1, test_takes=1, frames=3, test_frames=2,
                      atlas_size=64, seed=3, pose_noise_deg=noise)  # fmt: skip
    synthesize_subject(root, cfg, force=True)
    return root


@pytest.fixture(scope="module")
def noisy_subject(tmp_path_factory, anny_body):
    return _synth(tmp_path_factory.mktemp("noisy"), NOISE_DEG)


@pytest.fixture(scope="module")
def clean_subject(tmp_path_factory, anny_body):
    return _synth(tmp_path_factory.mktemp("clean"), 0.0)


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def _read_take(folder, take, body):
    sizes = anny_sizes(body)
    return params_from_dicts(
        [read_params_pkl(folder / take.params_file(f).name, sizes) for f in take.frames], body
    )


def test_offsets_receive_gradients_through_the_deformer(noisy_subject):
    """Finger offsets act on the occupancy only through the bone transforms (hands are not in
    the fields' condition): their gradient is non-zero exactly for the frames of the batch and
    matches a central finite difference of the loss."""
    subject = Subject.open(noisy_subject)
    body = open_subject_body(subject, None, None)
    config = small_config()
    cfg = replace(config.train, lambda_bone=0.0, lambda_joint=0.0, lambda_surface=0.0,
                  lambda_normal=0.0, lambda_rgb=0.0)  # fmt: skip
    avatar = XAvatar(config.model, body)
    initialise(avatar, body, 0, 0)
    frames = load_frames(subject, "train", body)
    poses = PoseOffsets(BodyParams.cat([f.params for f in frames]))
    pick = torch.tensor([0, 2])
    cond, tfs = poses.inputs(body, pick)  # zero offsets: exactly the frames' own inputs
    assert torch.allclose(tfs, torch.stack([frames[i].tfs for i in pick]), atol=1e-5)
    assert torch.allclose(cond, torch.stack([frames[i].cond for i in pick]), atol=1e-6)
    batch = sample_batch([frames[i] for i in pick], 600, 0.01, np.random.default_rng(0), True,
                         10, 10, 0.25, 0.4, hands_from_scan=True)  # fmt: skip
    step = TrainStep(avatar, L.BodyPriors(body), cfg)

    def loss():
        c, t = poses.inputs(body, pick)
        return step(batch, c, t, 0)["total"]

    loss().backward()
    grads = {k: v.grad.clone() for k, v in poses.offsets.items()}
    hand = grads["left_hand_pose"]
    assert hand[1].abs().max() == 0  # frame 1 is not in the batch
    assert hand[0].norm() > 1e-2 and hand[2].norm() > 1e-2
    assert grads["body_pose"][0].norm() > 1e-2
    # central finite difference along the hand gradient (ε = 0.5 mrad; measured 2 % apart)
    direction = hand / hand.norm()
    eps = 5e-4
    with torch.no_grad():
        poses.offsets["left_hand_pose"].add_(eps * direction)
        up = float(loss())
        poses.offsets["left_hand_pose"].sub_(2 * eps * direction)
        down = float(loss())
        poses.offsets["left_hand_pose"].add_(eps * direction)
    fd = (up - down) / (2 * eps)
    analytic = float(hand.norm())
    assert fd == pytest.approx(analytic, rel=0.05), (fd, analytic)


def test_clean_registrations_do_not_drift(clean_subject, noisy_subject, tmp_path):
    """Zero noise: after a few steps (the preset's schedule) the refined joints stay within a
    few millimetres of the registration, and the same run on the noisy subject moves them
    clearly farther; the refined files are the registration's with only the optimised fields
    changed."""
    steps = 4
    config = small_config(train__steps=steps, train__optimize_poses=True)
    c = config.train
    # Adam moves a value by about its learning rate a step (here: the warm-up's)
    budget = sum(c.pose_lr * min(1, (k + 1) / c.warmup_steps) for k in range(steps))
    moved = {}
    for name, data in (("clean", clean_subject), ("noisy", noisy_subject)):
        s = XAVATAR.fit(data, tmp_path / name, config)
        subject = Subject.open(data)
        body = open_subject_body(subject, None, None)
        take = subject.takes["train"][0]
        reg = read_take_params(take, body)
        refined = _read_take(refined_take(tmp_path / name, take.name) / "ANNY", take, body)
        for k in ("global_orient", "transl", "eye_pose"):
            assert torch.equal(getattr(refined, k), getattr(reg, k)), k
        moved[name] = pose_errors(body, refined, reg)
        assert 0 < s["pose_offsets"]["max_deg"] <= np.rad2deg(budget * 3**0.5) * 1.5
    # measured: 1.8 mm (clean) vs 3.4 mm (3° noise); Adam's first steps are nearly sign steps
    assert moved["clean"]["joint_position_mm"] < 2.5, moved
    assert moved["noisy"]["joint_position_mm"] > 1.5 * moved["clean"]["joint_position_mm"], moved
    assert "pose_prior" in _rows(tmp_path / "clean" / "log.csv")[0]


def test_resume_restores_the_offsets_exactly(noisy_subject, tmp_path):
    """2 + 2 steps with a resume log the losses of 4 straight steps and end with bitwise the
    same offsets (the checkpoint holds them and their Adam state)."""
    config = small_config(
        train__steps=4, train__optimize_poses=True, train__pose_lr=5e-3, train__deterministic=True
    )  # bitwise: one thread
    XAVATAR.fit(noisy_subject, tmp_path / "straight", config)
    XAVATAR.fit(noisy_subject, tmp_path / "resumed", config, max_steps=2)
    ckpt = torch.load(tmp_path / "resumed/checkpoints/last.pt", weights_only=True)
    assert set(ckpt["poses"]) == {f"offsets.{k}" for k in ("body_pose", "left_hand_pose",
                                  "right_hand_pose", "jaw_pose", "expression")}  # fmt: skip
    # the networks, the hand and head skinning grids and the texture field (their own
    # rates), the pose offsets
    assert len(ckpt["optimizer"]["param_groups"]) == 4
    XAVATAR.fit(None, tmp_path / "resumed", None, resume=True, max_steps=4)
    straight, resumed = (_rows(tmp_path / n / "log.csv") for n in ("straight", "resumed"))
    for a, b in zip(straight, resumed, strict=True):
        assert (a["total"], a["occ"], a["pose_prior"]) == (b["total"], b["occ"], b["pose_prior"])
    a, b = (torch.load(tmp_path / n / "checkpoints/last.pt", weights_only=True)["poses"]
            for n in ("straight", "resumed"))  # fmt: skip
    assert all(torch.equal(a[k], b[k]) for k in a), max(float((a[k] - b[k]).abs().max()) for k in a)
    assert max(v.abs().max() for v in a.values()) > 1e-3  # they did move
    for f in sorted((tmp_path / "straight/refined_params").rglob("*.pkl")):
        assert f.read_bytes() == (tmp_path / "resumed" / f.relative_to(tmp_path / "straight")
                                  ).read_bytes()  # fmt: skip


@pytest.mark.slow
def test_noisy_poses_move_toward_the_truth(noisy_subject, tmp_path):
    """With 3° noise per joint axis, a few steps of joint optimisation bring the posed joints
    closer to the true ones (true_params/ of the synthetic take).  On the displaced prior: the
    quick preset's scans prior is carried into the canonical pose along the *noisy*
    registrations, so its fingers hold the noise too (measured with it: hand joints 80.7 →
    65.3 mm, 0.81×; docs/model-and-training.md)."""
    out = tmp_path / "run"
    config = small_config(train__steps=8, train__optimize_poses=True, train__pose_lr=5e-3,
                          train__warmup_steps=0, model__geometry_prior="displaced")  # fmt: skip
    XAVATAR.fit(noisy_subject, out, config)
    subject = Subject.open(noisy_subject)
    body = open_subject_body(subject, None, None)
    take = subject.takes["train"][0]
    truth = _read_take(take.path / "true_params", take, body)
    noisy = pose_errors(body, read_take_params(take, body), truth)
    refined = pose_errors(body, _read_take(refined_take(out, take.name) / "ANNY", take, body),
                          truth)  # fmt: skip
    assert refined["joint_position_mm"] < 0.8 * noisy["joint_position_mm"], (noisy, refined)
    assert refined["hand_joint_position_mm"] < 0.8 * noisy["hand_joint_position_mm"]


def test_refused_where_it_cannot_work(noisy_subject, tmp_path, monkeypatch):
    with pytest.raises(XAvatarError, match="refined_params"):
        refined_take(tmp_path, "Take1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(XAvatarError, match="one process only"):
        fit_neural(noisy_subject, tmp_path / "run", small_config(train__optimize_poses=True),
                   "xavatar")  # fmt: skip
