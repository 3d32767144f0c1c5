"""Fitting SMPLX+D on synthetic subjects with known clothing offsets."""

import numpy as np
import pytest
import torch
import trimesh

from xavatar.animate.animator import animate
from xavatar.data.xhumans import Subject, read_scan_pkl
from xavatar.errors import XAvatarError
from xavatar.train.data import open_subject_body
from xavatar.train.displacements import fit_displacements, train_displacements


def test_minimal_subject_needs_no_offsets(minimal_subject):
    subject = Subject.open(minimal_subject)
    body = open_subject_body(subject, None, None)
    offsets, colors, count = fit_displacements(subject, body)
    assert (count == len(subject.all_takes("train")[0].frames)).all()
    norm = np.linalg.norm(offsets, axis=1)
    # the scan is the body surface, minus the tongue (226 vertices inside the closed mouth,
    # whose closest scan point is the mouth cavity a few millimetres away)
    assert (norm > 2e-4).sum() <= 226 and norm.max() < 0.01
    assert colors.min() >= 0 and colors.max() <= 1 and colors.std() > 0.05  # baked texture


def test_clothed_fit_reproduces_train_scans_and_animates(tiny_subject, tmp_path):
    run = tmp_path / "smplx-d"
    s = train_displacements(tiny_subject, run)
    assert 3 < s["mean_offset_mm"] < 30  # shirt, trousers, hair: millimetres to centimetres
    take = Subject.open(tiny_subject).all_takes("train")[0]
    a = animate(run, take.path, tmp_path / "anim")
    assert a["frames"] == len(take.frames) and a["method"] == "smplx-d"
    for k, frame in enumerate(take.frames):
        pred = trimesh.load(tmp_path / "anim" / f"{k:04d}_def.ply", process=False)
        scan = read_scan_pkl(take.mesh_file(frame))
        gt = trimesh.Trimesh(scan.vertices, scan.faces)
        _, dist, _ = trimesh.proximity.closest_point(gt, np.asarray(pred.vertices))
        # the mean offset explains the clothing up to its pose-dependent part
        assert np.median(dist) < 1.5e-3 and np.percentile(dist, 95) < 8e-3
        assert pred.visual.vertex_colors[:, :3].std() > 10
    with pytest.raises(XAvatarError, match="not empty"):
        train_displacements(tiny_subject, run)
    with pytest.raises(XAvatarError, match="not a neural avatar"):
        from xavatar.train.trainer import load_run

        load_run(run)


def test_snarf_condition_ignores_the_expression(anny_body):
    from xavatar.train.trainer import method_condition

    p = anny_body.zero_params(2)
    p.expression[1] = 0.7
    p.body_pose[:] = 0.2
    cond = anny_body.condition(p)
    snarf = method_condition("snarf", anny_body, cond)
    assert torch.equal(snarf[0], snarf[1])  # expression removed
    assert torch.equal(snarf[:, : 3 * anny_body.n_body], cond[:, : 3 * anny_body.n_body])
    assert torch.equal(method_condition("xavatar", anny_body, cond), cond)
