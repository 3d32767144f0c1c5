"""Triangulation recovers known points from synthetic cameras, rejects an outlier view, and the
depth test hides points behind a surface."""

import numpy as np

from xavatar.register.triangulate import dlt, projection_matrix, triangulate, visible_in
from xavatar.render.camera import Camera, orbit_cameras


def _cameras(n=6):
    k, ext = orbit_cameras(np.zeros(3), radius=3.0, count=n, width=400, height_px=600)
    return [Camera(k, e, 400, 600) for e in ext]


def test_dlt_recovers_known_points_and_rejects_an_outlier_view():
    rng = np.random.default_rng(0)
    world = rng.uniform(-0.4, 0.4, (20, 3))
    cams = _cameras()
    proj = np.stack([projection_matrix(c) for c in cams])
    pts = np.stack([c.project(world)[0] for c in cams])  # (V, L, 2)
    pts += rng.normal(0, 0.5, pts.shape)  # half-pixel detector noise
    conf = np.ones(pts.shape[:2])
    clean = triangulate(pts, conf, proj)
    assert np.abs(clean.points - world).max() < 0.01  # < 1 cm at 3 m with 0.5 px noise
    assert clean.used.all()
    # views 2 and 3 put landmarks 0..4 80 px off (a left/right swap, say): outvoted, dropped
    bad = pts.copy()
    bad[2, :5] += 80.0
    bad[3, :5] -= 60.0
    naive = dlt(bad, conf, proj)  # no rejection
    robust = triangulate(bad, conf, proj, max_error_px=6.0)
    assert np.linalg.norm(naive[:5] - world[:5], axis=1).min() > 0.02
    assert np.linalg.norm(robust.points[:5] - world[:5], axis=1).max() < 0.01
    assert not robust.used[2:4, :5].any() and robust.used[:, 5:].all()
    assert (robust.error_px[:5] < 3).all()


def test_confidence_weights_and_too_few_views():
    world = np.array([[0.1, 0.2, 0.0], [0.0, 0.0, 0.1]])
    cams = _cameras(4)
    proj = np.stack([projection_matrix(c) for c in cams])
    pts = np.stack([c.project(world)[0] for c in cams])
    conf = np.ones((4, 2))
    conf[1:, 1] = 0.0  # landmark 1 seen by one view only
    pts[0, 0] += 40.0
    conf[0, 0] = 0.01  # a bad but nearly weightless detection barely moves the point
    weighted = dlt(pts, conf, proj)
    assert np.linalg.norm(weighted[0] - world[0]) < 0.005
    out = triangulate(pts, conf, proj)  # and the robust vote drops that view altogether
    assert np.linalg.norm(out.points[0] - world[0]) < 1e-6 and not out.used[0, 0]
    assert np.isnan(out.points[1]).all() and out.confidence[1] == 0 and not out.used[:, 1].any()
    assert out.confidence[0] == 1.0


def test_visibility_against_depth():
    cam = _cameras(1)[0]  # on +Z, looking at the origin from 3 m
    depth = np.full((cam.height, cam.width), 2.5)  # a wall 0.5 m in front of the origin
    pts = np.array([[0.0, 0.0, 0.55], [0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    vis = visible_in(pts, [cam], [depth], tolerance=0.1)[0]
    assert vis.tolist() == [True, False, False]  # in front · hidden · outside the image


def test_every_fair_view_counts_under_detector_scatter():
    """MediaPipe-like scatter (σ 6 px in every view) and a swapped detection in two views: with
    a threshold above the scatter the estimate uses the good views and is as accurate as their
    plain DLT, the swapped ones are dropped; a threshold below it keeps few views and is
    worse."""
    rng = np.random.default_rng(3)
    world = rng.uniform(-0.3, 0.3, (200, 3))
    cams = _cameras(8)
    proj = np.stack([projection_matrix(c) for c in cams])
    pts = np.stack([c.project(world)[0] for c in cams]) + rng.normal(0, 6.0, (8, 200, 2))
    pts[[1, 6], :50] += 90.0  # a swapped detection in two views for the first 50 points
    conf = np.ones(pts.shape[:2])
    out = triangulate(pts, conf, proj, max_error_px=20.0)
    err = np.linalg.norm(out.points - world, axis=1)
    oracle_w = conf.copy()
    oracle_w[[1, 6], :50] = 0.0  # the DLT of exactly the good views
    oracle = np.linalg.norm(dlt(pts, oracle_w, proj) - world, axis=1)
    assert np.median(err) < 1.2 * np.median(oracle), (np.median(err), np.median(oracle))
    assert not out.used[[1, 6], :50].any()
    assert out.used[:, 50:].sum(0).mean() > 7.5  # nearly every view of the clean points
    tight = triangulate(pts, conf, proj, max_error_px=6.0)
    assert out.used.sum() > 1.5 * tight.used.sum()
    tight_err = np.linalg.norm(tight.points - world, axis=1)
    assert np.median(tight_err) > 1.2 * np.median(err)
