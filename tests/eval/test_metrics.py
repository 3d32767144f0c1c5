import numpy as np
import pytest
import trimesh

from xavatar.body.parts import PartLabel
from xavatar.eval.metrics import bbox_iou, frame_metrics


def _sphere(r, center=(0, 0, 0)):
    s = trimesh.creation.icosphere(subdivisions=5, radius=r)
    s.apply_translation(center)
    return s


def test_concentric_spheres_have_known_metrics():
    pred, gt = _sphere(0.52), _sphere(0.50)
    m = frame_metrics(pred, gt, None, None, samples=5000, iou_points=50_000)
    assert m["all/cd"] == pytest.approx(20.0, abs=0.3)  # 2 cm apart everywhere
    assert m["all/cd_max"] == pytest.approx(20.0, abs=0.5)
    assert m["all/nc"] == pytest.approx(1.0, abs=1e-3)
    assert m["all/iou_volume"] == pytest.approx((0.50 / 0.52) ** 3, abs=0.01)
    assert m["all/iou_bbox"] == pytest.approx((1.00 / 1.04) ** 3, abs=1e-3)
    assert "hands/cd" not in m  # no registration: no part metrics


def test_shifted_cube_iou_and_part_restriction():
    gt = trimesh.creation.box(extents=(1, 1, 1))
    pred = gt.copy()
    pred.apply_translation((0.1, 0, 0))
    reg = np.random.default_rng(0).uniform(-0.5, 0.5, (2000, 3))
    labels = np.full(len(reg), int(PartLabel.BODY))
    labels[reg[:, 0] > 0.3] = PartLabel.LEFT_HAND
    labels[reg[:, 0] < -0.3] = PartLabel.RIGHT_HAND
    labels[(np.abs(reg[:, 0]) < 0.1) & (reg[:, 1] > 0.4)] = PartLabel.FACE
    m = frame_metrics(pred, gt, reg, labels, samples=4000, iou_points=50_000)
    assert m["all/iou_bbox"] == pytest.approx(0.9 / 1.1, abs=1e-6)
    assert m["all/iou_volume"] == pytest.approx(0.9 / 1.1, abs=0.01)
    assert 0.8 < m["all/nc"] < 0.97  # the 10 cm overhang meets the other cube edge-on
    # the hands are the x-extremes: their samples include the ±x faces, 10 cm apart
    assert m["hands/cd_max"] > 50 and m["hands/cd"] > m["face/cd"]
    assert bbox_iou(np.zeros((0, 3)), np.ones((3, 3))) != bbox_iou(
        np.zeros((0, 3)), np.ones((3, 3))
    )


def test_identical_meshes_are_perfect():
    gt = _sphere(0.3)
    m = frame_metrics(gt, gt.copy(), None, None, samples=3000, iou_points=20_000)
    assert m["all/cd"] < 0.01 and m["all/nc"] > 0.999 and m["all/iou_volume"] > 0.999


def test_face_metrics_use_the_official_face_label_only():
    """The official evaluator's face set is its ``face`` label list: samples nearest to
    eyes/mouth vertices are not face samples (all-eyes/mouth labels leave the face empty)."""
    gt = trimesh.creation.box(extents=(1, 1, 1))
    pred = gt.copy()
    pred.apply_translation((0.01, 0, 0))
    reg = np.random.default_rng(0).uniform(-0.5, 0.5, (500, 3))
    eyes = frame_metrics(pred, gt, reg, np.full(len(reg), int(PartLabel.EYES_MOUTH)),
                         samples=1000, iou_points=1000)  # fmt: skip
    assert np.isnan(eyes["face/cd"])
    face = frame_metrics(pred, gt, reg, np.full(len(reg), int(PartLabel.FACE)), samples=1000,
                         iou_points=1000)  # fmt: skip
    assert face["face/cd"] == pytest.approx(face["all/cd"], rel=1e-6)


def test_part_box_iou_is_the_official_statistic_averaged_over_draws():
    """Draw 0 is the official single draw (hand-computed here: one box per hand, their mean;
    one box for the face); more draws average further draws of the same statistic, which
    narrows its spread over seeds."""
    from scipy.spatial import cKDTree

    from xavatar.eval.metrics import part_bbox_ious, sample_surface

    gt = _sphere(0.3)
    pred = _sphere(0.302)
    reg = np.asarray(gt.vertices)
    labels = np.full(len(reg), int(PartLabel.BODY))
    labels[reg[:, 1] > 0.25] = PartLabel.FACE  # a small cap: few samples, a noisy box
    labels[reg[:, 0] > 0.25] = PartLabel.LEFT_HAND
    labels[reg[:, 0] < -0.25] = PartLabel.RIGHT_HAND
    one = frame_metrics(pred, gt, reg, labels, samples=2000, seed=3, iou_points=1000,
                        bbox_draws=1)  # fmt: skip
    pp, gp = sample_surface(pred, 2000, 3)[0], sample_surface(gt, 2000, 4)[0]
    tree = cKDTree(reg)
    lp, lg = labels[tree.query(pp)[1]], labels[tree.query(gp)[1]]

    def box(label):
        return bbox_iou(pp[lp == label], gp[lg == label])

    assert one["face/iou_bbox"] == pytest.approx(box(PartLabel.FACE), abs=1e-12)
    hands = (box(PartLabel.LEFT_HAND) + box(PartLabel.RIGHT_HAND)) / 2
    assert one["hands/iou_bbox"] == pytest.approx(hands, abs=1e-12)
    # even seeds only: a scan's draw (seed + 1) must not be the next prediction's draw
    seeds = range(0, 24, 2)
    single = [frame_metrics(pred, gt, reg, labels, samples=2000, seed=s, iou_points=1000,
                            bbox_draws=1)["face/iou_bbox"] for s in seeds]  # fmt: skip
    many = [frame_metrics(pred, gt, reg, labels, samples=2000, seed=s, iou_points=1000,
                          bbox_draws=8)["face/iou_bbox"] for s in seeds]  # fmt: skip
    assert np.std(many) < 0.6 * np.std(single)
    assert abs(np.mean(many) - np.mean(single)) < 3 * np.std(single) / np.sqrt(len(single))
    with pytest.raises(ValueError, match="draws"):
        part_bbox_ious(pred, gt, tree, labels, {"face": [(PartLabel.FACE,)]}, 100, 0, 0)
