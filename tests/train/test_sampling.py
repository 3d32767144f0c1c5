"""Part-aware point sampling: the official shares, the uniform share and box, labels."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from xavatar.body import PartLabel
from xavatar.data.xhumans import Subject
from xavatar.train.data import PART_SHARES, _counts, frame_bbox, load_frames, sample_frame


def test_counts_follow_the_official_split_and_the_uniform_override():
    assert _counts(5700) == PART_SHARES
    c = _counts(1000, uniform_fraction=0.25)
    assert c["uniform"] == 250 and sum(c.values()) == pytest.approx(1000, abs=3)
    assert c["left_hand"] == c["right_hand"] and c["body"] == pytest.approx(2 * c["face"], abs=1)


def test_sampled_points_have_the_right_labels_and_box(tiny_subject, anny_body):
    from xavatar.data.subject_body import open_subject_body

    body = open_subject_body(Subject.open(tiny_subject), None, None)
    frame = load_frames(Subject.open(tiny_subject), "train", body)[0]
    rng = np.random.default_rng(0)
    pts, occ, labels, *_ = sample_frame(frame, 2000, 0.01, rng, True, 10, 10,
                                        uniform_fraction=0.5, uniform_pad=0.4)  # fmt: skip
    c = _counts(2000, 0.5)
    lo, hi = frame_bbox(frame, 0.4)
    uniform = pts[: c["uniform"]]
    assert (uniform >= lo).all() and (uniform <= hi).all()
    assert (uniform < frame_bbox(frame, 0.1)[0]).any()  # the wider box is really used
    assert (labels[: c["uniform"] + c["body"]] == PartLabel.BODY).all()
    hands = np.isin(labels, (PartLabel.LEFT_HAND, PartLabel.RIGHT_HAND))
    assert hands.sum() == c["left_hand"] + c["right_hand"]
    assert 0.05 < occ.mean() < 0.7  # near-surface samples are split inside / outside
    # colour samples: from the textured-surface pool, part-weighted (face + eyes/mouth 35 %)
    *_, surface, colors, normals = sample_frame(frame, 200, 0.01, rng, True, 10, 400)
    assert surface.shape == (410, 3) and colors.shape == (410, 3) and normals.shape == (410, 3)
    pool_pts, pool_colors, pool_labels = frame.color_pool
    tree = cKDTree(pool_pts)
    dist, idx = tree.query(surface[10:])
    assert dist.max() < 1e-6  # pool points, with their pool colours
    assert np.allclose(colors[10:], pool_colors[idx])
    face = np.isin(pool_labels[idx], (PartLabel.FACE, PartLabel.EYES_MOUTH)).mean()
    assert 0.3 < face < 0.4, face
    pool_face = np.isin(pool_labels, (PartLabel.FACE, PartLabel.EYES_MOUTH)).mean()
    assert pool_face < 0.15  # far more than their share of the surface
    # train.color_sampling = "uniform": the surface's own shares
    *_, surface, _, _ = sample_frame(frame, 200, 0.01, rng, True, 10, 2000, color_by_part=False)
    uniform_face = np.isin(pool_labels[tree.query(surface[10:])[1]],
                           (PartLabel.FACE, PartLabel.EYES_MOUTH)).mean()  # fmt: skip
    assert abs(uniform_face - pool_face) < 0.03, (uniform_face, pool_face)


def test_level_points_lie_on_the_surface_their_part_is_trained_on(tiny_subject, anny_body):
    from xavatar.data.subject_body import open_subject_body
    from xavatar.train.data import COLOR_SHARES

    body = open_subject_body(Subject.open(tiny_subject), None, None)
    frame = load_frames(Subject.open(tiny_subject), "train", body)[0]
    rng = np.random.default_rng(0)
    before = sample_frame(frame, 200, 0.01, np.random.default_rng(1), True, 10, 30)
    *_, surface, colors, normals = sample_frame(frame, 200, 0.01, rng, True, 10, 30, n_level=300)
    assert surface.shape == (340, 3) and colors.shape == normals.shape == (340, 3)
    level = surface[10:310]
    scan_v, reg_v = np.asarray(frame.scan.vertices), np.asarray(frame.registration.vertices)
    d_scan, i_scan = cKDTree(scan_v).query(level)
    d_reg, i_reg = cKDTree(reg_v).query(level)
    hands = (PartLabel.LEFT_HAND, PartLabel.RIGHT_HAND)
    on_reg_hand = (d_reg < 1e-7) & np.isin(frame.reg_labels[i_reg], hands)
    on_scan = (d_scan < 1e-7) & ~np.isin(frame.scan_labels[i_scan], hands)
    assert (on_reg_hand | on_scan).all()  # hands from the registration, the rest from the scan
    c = _counts(300, shares=COLOR_SHARES)
    assert on_reg_hand.sum() == c["left_hand"] + c["right_hand"]
    assert np.isin(frame.scan_labels[i_scan[on_scan]], (PartLabel.FACE,)).sum() == c["face"]
    # with no level points the draws are those of before: nothing else changes
    again = sample_frame(frame, 200, 0.01, np.random.default_rng(1), True, 10, 30, n_level=0)
    assert all(np.array_equal(a, b) for a, b in zip(before, again, strict=True) if a is not None)


def test_surface_color_pool_reads_the_atlas_between_vertices():
    """Two triangles of a unit square, UVs = (x, y), an atlas whose red channel ramps with u
    and green with v: area-uniform samples get the atlas colour at their own position (not
    the corner vertices'), and cover the square evenly."""
    import trimesh

    from xavatar.train.data import surface_color_pool

    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    mesh = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)
    uvs = v[:, :2].astype(np.float32)
    ramp = np.linspace(0, 255, 256)
    atlas = np.zeros((256, 256, 3), np.uint8)
    atlas[..., 0] = np.round(ramp)[None, :]  # red = u (columns)
    atlas[..., 1] = np.round(ramp)[::-1, None]  # green = v (row 0 is v = 1)
    pts, colors = surface_color_pool(mesh, uvs, atlas, 4000, seed=0)
    assert pts.shape == (4000, 3) and colors.shape == (4000, 3)
    assert np.abs(colors[:, 0] - pts[:, 0]).max() < 0.01
    assert np.abs(colors[:, 1] - pts[:, 1]).max() < 0.01
    assert abs((pts[:, 0] < 0.5).mean() - 0.5) < 0.05
