"""Reconstruction metrics of X-Avatar's evaluation (SPEC §8, reference §6).

Per frame, for All / Hands / Face:

* CD (mm): mean of the two directional means of point-to-**surface** distances, 10k area-weighted
  samples per mesh; CD-MAX (mm): mean of the two directional maxima.
* NC: mean |cos| between each sample's face normal and the normal of the closest face on the
  other mesh, over both directions.
* IoU: ``iou_bbox`` — the official evaluator's axis-aligned bounding-box IoU, what the paper's
  IoU column is (the report's Tab. 7 table); ``iou_volume`` — volumetric IoU of occupancy at
  points sampled uniformly in the union of both bounding boxes, reported under its own name.
  For hands and face the box IoU is that of the part's surface samples, and a single draw of
  samples is too few to rank meshes by (a face holds ~200 of the 10k): on the demo's subject
  the 12-frame mean of one draw spreads 0.005–0.007 (std over seeds;
  benchmarks/bench_metric_noise.py), while a perfect mesh scores 0.890 against its own scan
  and the default demo's avatar 0.891.  So part box IoUs are the mean over ``bbox_draws``
  independent draws of the official statistic (the first is the draw every other metric
  uses): the same expectation as the official single draw and, at 16, a quarter of its
  spread by construction (measured with 8 seeds: 2–11× less).

Parts: samples of both meshes are labelled by their nearest registration vertex (face: the
official ``face`` label only, not ``eyes_mouth``); hand (face)
metrics compare the hand (face) samples of one mesh against the **whole** other mesh, in both
directions, like the official evaluator.  Hand IoU is the mean of left and right.
"""

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from xavatar.body.parts import PartLabel

PARTS = ("all", "hands", "face")
#: The face set of the official evaluator: its ``face`` label list, which leaves out the
#: ``eyes_mouth`` vertices (eye sockets, lips and mouth cavity; sampled separately in training).
FACE_LABELS = (PartLabel.FACE,)
METRICS = ("cd", "cd_max", "nc", "iou_volume", "iou_bbox")


@dataclass
class Samples:
    points: np.ndarray  # (N, 3)
    normals: np.ndarray  # (N, 3)
    labels: np.ndarray | None  # (N,) part labels


def sample_surface(mesh: trimesh.Trimesh, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    points, faces = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(points), np.asarray(mesh.face_normals[faces])


def _directional(src: Samples, dst: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Point-to-surface distances (N,) and |cos| normal consistency (N,) of src vs mesh dst."""
    closest, dist, tri = trimesh.proximity.closest_point(dst, src.points)
    cos = np.abs(np.einsum("ij,ij->i", src.normals, dst.face_normals[tri]))
    return np.asarray(dist), np.nan_to_num(cos, nan=1.0)


def bbox_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Axis-aligned bounding-box IoU of two point sets (N, 3), (M, 3)."""
    if len(a) == 0 or len(b) == 0:
        return float("nan")
    lo, hi = np.maximum(a.min(0), b.min(0)), np.minimum(a.max(0), b.max(0))
    inter = np.prod(np.clip(hi - lo, 0, None))
    vol = lambda p: np.prod(p.max(0) - p.min(0))  # noqa: E731
    return float(inter / (vol(a) + vol(b) - inter))


#: Padding (m) of a part's region box in the volumetric IoU.
REGION_PAD = 0.02


def region_box(region: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The box (lo, hi) a part's volumetric IoU samples: its registration vertices (N, 3)'
    bounding box padded by REGION_PAD."""
    return region.min(0) - REGION_PAD, region.max(0) + REGION_PAD


def volume_iou(pred: trimesh.Trimesh, gt: trimesh.Trimesh, region: np.ndarray | None, count: int,
               rng) -> float:  # fmt: skip
    """Volumetric IoU from ``count`` uniform points in the union bbox (of ``region`` points if
    given: :func:`region_box`)."""
    if region is not None:
        if len(region) == 0:
            return float("nan")
        lo, hi = region_box(region)
    else:
        lo = np.minimum(pred.bounds[0], gt.bounds[0])
        hi = np.maximum(pred.bounds[1], gt.bounds[1])
    pts = rng.uniform(lo, hi, (count, 3))
    a, b = pred.ray.contains_points(pts), gt.ray.contains_points(pts)
    union = (a | b).sum()
    return float((a & b).sum() / union) if union else float("nan")


def nanmean(values) -> float:
    """Mean over the finite values; NaN (no warning) when there are none."""
    values = np.asarray(values, float)
    values = values[~np.isnan(values)]
    return float(values.mean()) if len(values) else float("nan")


#: Draws of surface samples the hand and face box IoUs are averaged over (module docstring).
BBOX_DRAWS = 16


def part_bbox_ious(pred: trimesh.Trimesh, gt: trimesh.Trimesh, tree: cKDTree,
                   registration_labels: np.ndarray, groups: dict[str, list[tuple]],
                   samples: int, seed: int, draws: int,
                   first: tuple[np.ndarray, ...] | None = None) -> dict[str, float]:  # fmt: skip
    """The official part box IoUs — each mesh's ``samples`` surface samples labelled by their
    nearest registration vertex (``tree``); per part of ``groups`` ({part: [labels, ...]}) the
    box IoU of the samples of each group of labels (one box per group) — each averaged over
    ``draws`` draws, then over the part's groups.  ``first`` (pred samples, gt samples, pred
    labels, gt labels) is draw 0 when given."""
    if draws < 1:
        raise ValueError(f"draws must be ≥ 1, got {draws}")
    values = {part: [[] for _ in lists] for part, lists in groups.items()}
    for k in range(draws):
        if k == 0 and first is not None:
            pp, gp, lp, lg = first
        else:
            pp = sample_surface(pred, samples, seed + 7919 * k)[0]
            gp = sample_surface(gt, samples, seed + 7919 * k + 1)[0]
            lp = registration_labels[tree.query(pp)[1]]
            lg = registration_labels[tree.query(gp)[1]]
        for part, lists in groups.items():
            for j, labels in enumerate(lists):
                values[part][j].append(bbox_iou(pp[np.isin(lp, labels)], gp[np.isin(lg, labels)]))
    return {part: nanmean([nanmean(v) for v in per]) for part, per in values.items()}


def frame_metrics(pred: trimesh.Trimesh, gt: trimesh.Trimesh, registration: np.ndarray | None,
                  registration_labels: np.ndarray | None, samples: int = 10_000, seed: int = 0,
                  iou_points: int = 100_000,
                  bbox_draws: int = BBOX_DRAWS) -> dict[str, float]:  # fmt: skip
    """All metrics of one predicted mesh against its ground-truth scan (metres in, mm out);
    ``bbox_draws`` sample draws for the hand and face box IoUs (1: the official single draw)."""
    rng = np.random.default_rng(seed)
    pp, pn = sample_surface(pred, samples, seed)
    gp, gn = sample_surface(gt, samples, seed + 1)
    labels_p = labels_g = None
    if registration is not None:
        tree = cKDTree(registration)
        labels_p = registration_labels[tree.query(pp)[1]]
        labels_g = registration_labels[tree.query(gp)[1]]
    sp, sg = Samples(pp, pn, labels_p), Samples(gp, gn, labels_g)
    d_pg, c_pg = _directional(sp, gt)
    d_gp, c_gp = _directional(sg, pred)
    out: dict[str, float] = {}

    def fill(part, mp, mg, iou_v, iou_b):
        if mp.sum() == 0 or mg.sum() == 0:
            for m in METRICS:
                out[f"{part}/{m}"] = float("nan")
            return
        out[f"{part}/cd"] = 1000 * (d_pg[mp].mean() + d_gp[mg].mean()) / 2
        out[f"{part}/cd_max"] = 1000 * (d_pg[mp].max() + d_gp[mg].max()) / 2
        out[f"{part}/nc"] = float((c_pg[mp].mean() + c_gp[mg].mean()) / 2)
        out[f"{part}/iou_volume"] = iou_v
        out[f"{part}/iou_bbox"] = iou_b

    ones_p, ones_g = np.ones(len(pp), bool), np.ones(len(gp), bool)
    fill("all", ones_p, ones_g, volume_iou(pred, gt, None, iou_points, rng),
         bbox_iou(np.asarray(pred.vertices), np.asarray(gt.vertices)))  # fmt: skip
    if labels_p is not None:
        hands = (PartLabel.LEFT_HAND, PartLabel.RIGHT_HAND)
        hp, hg = np.isin(labels_p, hands), np.isin(labels_g, hands)
        iou_v = nanmean([volume_iou(pred, gt, registration[registration_labels == h],
                                       iou_points // 4, rng) for h in hands])  # fmt: skip
        # one box per hand (then their mean), one box for the face labels
        groups = {"hands": [(h,) for h in hands], "face": [FACE_LABELS]}
        boxes = part_bbox_ious(pred, gt, tree, registration_labels, groups, samples, seed,
                               bbox_draws, first=(pp, gp, labels_p, labels_g))  # fmt: skip
        fill("hands", hp, hg, float(iou_v), boxes["hands"])
        face = FACE_LABELS
        fp, fg = np.isin(labels_p, face), np.isin(labels_g, face)
        region = registration[np.isin(registration_labels, face)]
        fill("face", fp, fg, volume_iou(pred, gt, region, iou_points // 4, rng),
             boxes["face"])  # fmt: skip
    return out
