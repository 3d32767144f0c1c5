"""Training frames from a subject folder, and part-aware point sampling (reference §4.6).

Every frame is moved to a translation-free frame (scan − transl, transl = 0 in the pose), as
the official code does.  Scan vertices get the part label of their nearest registration vertex.
"""

import logging
from dataclasses import dataclass, replace

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree
from torch import Tensor

from xavatar.body import PartLabel
from xavatar.body.base import BodyModel, BodyParams
from xavatar.data.params import read_take_params
from xavatar.data.xhumans import Subject, read_scan_pkl
from xavatar.errors import DataError

log = logging.getLogger(__name__)

#: Shares of the official per-frame split (5700 points: 200 uniform, 2000 body, 1000 face,
#: 1000 eyes/mouth, 750 + 750 hands from the registration).
PART_SHARES = {"uniform": 200, "body": 2000, "face": 1000, "eyes_mouth": 1000, "left_hand": 750,
               "right_hand": 750}  # fmt: skip


@dataclass
class Frame:
    """One training frame (translation-free).  cond (C,), tfs (J, 4, 4) canonical → posed."""

    take: str
    frame: int
    cond: Tensor
    tfs: Tensor
    scan: trimesh.Trimesh
    scan_labels: np.ndarray  # (Vs,)
    scan_colors: np.ndarray  # (Vs, 3) float in [0, 1]
    registration: trimesh.Trimesh
    reg_labels: np.ndarray  # (V,) body part labels
    params: BodyParams | None = None  # the registration (1 frame, translation-free)


def load_frames(subject: Subject, split: str, body: BodyModel, every: int = 1) -> list[Frame]:
    frames = []
    faces = body.faces.numpy()
    labels = body.part_labels.numpy()
    for take in subject.all_takes(split):
        params = read_take_params(take, body)
        transl = params.transl.clone()
        params = replace(params, transl=torch.zeros_like(transl))
        with torch.no_grad():
            out = body(params)
            cond = body.condition(params)
        for i, f in enumerate(take.frames):
            if i % every:
                continue
            scan = read_scan_pkl(take.mesh_file(f))
            v = scan.vertices - transl[i].numpy()
            baked = take.scan_colors(f, scan)
            colors = np.full((len(v), 3), 0.5) if baked is None else baked / 255.0
            reg_v = out.vertices[i].numpy()
            _, nearest = cKDTree(reg_v).query(v)
            mesh = trimesh.Trimesh(v, scan.faces, process=False)
            frames.append(Frame(take.name, f, cond[i], out.bone_transforms[i], mesh,
                                labels[nearest], colors.astype(np.float32),
                                trimesh.Trimesh(reg_v, faces, process=False), labels,
                                params[i]))  # fmt: skip
    if not frames:
        raise DataError(f"{subject.root}: no {split} frames")
    return frames


@dataclass
class PointBatch:
    """Samples of B frames: points (B, N, 3) deformed space, occupancy (B, N) in {0, 1},
    labels (N,) part labels or None; surface points (B, S, 3) with colours, normals, and the
    first ``normal_count`` of them on the face."""

    points: Tensor
    occupancy: Tensor
    labels: Tensor | None
    surface: Tensor
    surface_colors: Tensor
    surface_normals: Tensor
    normal_count: int


def _counts(total: int, uniform_fraction: float | None = None) -> dict[str, int]:
    """Points per category; ``uniform_fraction`` overrides the official uniform share and the
    surface categories keep their relative shares."""
    shares = dict(PART_SHARES)
    if uniform_fraction is not None:
        rest = sum(v for k, v in shares.items() if k != "uniform")
        shares["uniform"] = rest * uniform_fraction / max(1e-9, 1 - uniform_fraction)
    scale = total / sum(shares.values())
    return {k: max(1, int(round(v * scale))) for k, v in shares.items()}


def _contains(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    return mesh.ray.contains_points(points) if len(points) else np.zeros(0, bool)


def sample_frame(frame: Frame, n: int, sigma: float, rng: np.random.Generator, part_aware: bool,
                 n_normal: int, n_color: int, uniform_fraction: float | None = None,
                 uniform_pad: float = 0.1, hands_from_scan: bool = False):  # fmt: skip
    """Points, occupancy and labels for one frame (numpy).  Uniform points fill the scan's
    bounding box padded by ``uniform_pad`` (m).  Hand samples (part-aware only) lie around the
    registration's hand vertices with the registration's occupancy, as in X-Avatar, or with
    ``hands_from_scan`` around the scan's hand vertices with the scan's occupancy (when the
    registration is not trusted: pose optimisation)."""
    sv, sl = np.asarray(frame.scan.vertices), frame.scan_labels
    c = _counts(n, uniform_fraction)
    lo, hi = frame_bbox(frame, uniform_pad)
    chunks, occ, labs = [], [], []
    uniform = rng.uniform(lo, hi, (c["uniform"], 3))
    if part_aware:

        def pick(mask, k):
            idx = np.flatnonzero(mask)
            if len(idx) == 0:
                idx = np.arange(len(sv))
            return sv[rng.choice(idx, k)] + rng.normal(0, sigma, (k, 3))

        body_pts = np.concatenate([uniform, pick(sl == PartLabel.BODY, c["body"])])
        face_pts = pick(sl == PartLabel.FACE, c["face"])
        em_pts = pick(sl == PartLabel.EYES_MOUTH, c["eyes_mouth"])
        for pts, lab in ((body_pts, PartLabel.BODY), (face_pts, PartLabel.FACE),
                         (em_pts, PartLabel.EYES_MOUTH)):  # fmt: skip
            chunks.append(pts)
            occ.append(_contains(frame.scan, pts))
            labs.append(np.full(len(pts), int(lab)))
        rv = np.asarray(frame.registration.vertices)
        for lab, key in ((PartLabel.LEFT_HAND, "left_hand"), (PartLabel.RIGHT_HAND, "right_hand")):
            if hands_from_scan:
                pts = pick(sl == lab, c[key])
                occ.append(_contains(frame.scan, pts))
            else:
                idx = np.flatnonzero(frame.reg_labels == lab)
                pts = rv[rng.choice(idx, c[key])] + rng.normal(0, sigma, (c[key], 3))
                occ.append(_contains(frame.registration, pts))  # hands: from the registration
            chunks.append(pts)
            labs.append(np.full(len(pts), int(lab)))
    else:  # SNARF-style: uniform + whole-scan surface samples, no labels
        k = n - len(uniform)
        pts = sv[rng.integers(0, len(sv), k)] + rng.normal(0, sigma, (k, 3))
        chunks = [uniform, pts]
        occ = [_contains(frame.scan, uniform), _contains(frame.scan, pts)]
    points = np.concatenate(chunks).astype(np.float32)
    occupancy = np.concatenate(occ).astype(np.float32)
    labels = np.concatenate(labs) if part_aware else None
    # surface points: face vertices first (normal loss), then random vertices (colour loss)
    face_idx = np.flatnonzero(sl == PartLabel.FACE)
    normal_idx = rng.choice(face_idx if len(face_idx) else np.arange(len(sv)), n_normal)
    color_idx = rng.integers(0, len(sv), n_color)
    surf_idx = np.concatenate([normal_idx, color_idx])
    normals = np.asarray(frame.scan.vertex_normals)[surf_idx]
    return points, occupancy, labels, sv[surf_idx], frame.scan_colors[surf_idx], normals


def sample_batch(frames: list[Frame], n: int, sigma: float, rng, part_aware: bool, n_normal: int,
                 n_color: int, uniform_fraction: float | None = None, uniform_pad: float = 0.1,
                 hands_from_scan: bool = False) -> PointBatch:  # fmt: skip
    parts = [sample_frame(f, n, sigma, rng, part_aware, n_normal, n_color, uniform_fraction,
                          uniform_pad, hands_from_scan) for f in frames]  # fmt: skip
    labels = parts[0][2]
    t = lambda k: torch.from_numpy(np.stack([p[k] for p in parts]).astype(np.float32))  # noqa: E731
    return PointBatch(t(0), t(1), None if labels is None else torch.from_numpy(labels), t(3), t(4),
                      t(5), n_normal)  # fmt: skip


def frame_bbox(frame: Frame, pad: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(frame.scan.vertices)
    return v.min(0) - pad, v.max(0) + pad
