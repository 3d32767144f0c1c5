"""Fitting SMPLX+D on synthetic subjects with known clothing offsets."""

import numpy as np
import pytest
import trimesh

from xavatar.animate.animator import animate
from xavatar.data.subject_body import open_subject_body
from xavatar.data.xhumans import Subject, read_scan_pkl
from xavatar.errors import XAvatarError
from xavatar.methods import load_run
from xavatar.methods.smplx_d import METHOD, SmplxDConfig
from xavatar.run import read_run_record
from xavatar.train.displacements import fit_displacements


def test_minimal_subject_needs_no_offsets(minimal_subject):
    subject = Subject.open(minimal_subject)
    body = open_subject_body(subject, None, None)
    offsets, colors, count, spread = fit_displacements(subject, body)
    assert (count == len(subject.all_takes("train")[0].frames)).all()
    norm = np.linalg.norm(offsets, axis=1)
    # the scan is the body surface minus the tongue (226 vertices inside the closed mouth,
    # whose closest scan point is the mouth cavity up to ~3 cm away): only they move
    faces = body.faces.numpy()
    comps = trimesh.graph.connected_components(
        trimesh.Trimesh(body.canonical_vertices.numpy(), faces, process=False).edges,
        nodes=np.arange(body.num_vertices))  # fmt: skip
    tongue = np.zeros(body.num_vertices, bool)
    tongue[sorted(comps, key=len)[-2]] = True
    assert tongue.sum() == 226
    assert norm[~tongue].max() < 2e-4 and (norm[tongue] > 2e-4).mean() > 0.9
    assert norm[tongue].max() < 0.04
    assert np.percentile(spread[~tongue], 99) < 1e-3  # the same offset in every frame
    assert colors.min() >= 0 and colors.max() <= 1 and colors.std() > 0.05  # baked texture


def test_clothed_fit_reproduces_train_scans_and_animates(tiny_subject, tmp_path):
    run = tmp_path / "smplx-d"
    s = METHOD.fit(tiny_subject, run)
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
        METHOD.fit(tiny_subject, run)
    record = read_run_record(run)
    assert record.method == "smplx-d" and record.config == {"max_offset": 0.1, "every": 1}
    model, _ = load_run(run)
    assert model.body.num_vertices == len(model.model.offsets)


def test_every_second_frame_and_bad_settings(tiny_subject, tmp_path):
    take = Subject.open(tiny_subject).all_takes("train")
    s = METHOD.fit(tiny_subject, tmp_path / "a", SmplxDConfig(every=2))
    assert s["unmatched"] >= 0
    with np.load(tmp_path / "a" / "displacements.npz") as z:
        frames = z["frames"]
    assert frames.max() == sum(len(t.frames[::2]) for t in take)
    with pytest.raises(XAvatarError, match="every"):
        METHOD.fit(tiny_subject, tmp_path / "b", SmplxDConfig(every=0))
    with pytest.raises(XAvatarError, match="max-offset must be > 0"):
        METHOD.fit(tiny_subject, tmp_path / "b", SmplxDConfig(max_offset=-1))
    assert not (tmp_path / "b").exists()
    (tmp_path / "a" / "displacements.npz").write_bytes(b"not an npz")
    with pytest.raises(XAvatarError, match="not a readable displacements file"):
        load_run(tmp_path / "a")
