"""Training frames from a subject folder, and part-aware point sampling (reference §4.6–4.7).

Two sources: posed scans (:func:`load_frames`, occupancy supervision) and RGB-D point clouds
(:func:`load_cloud_frames`, SDF supervision: every observed point lies on the surface).
Every frame is moved to a translation-free frame (scan − transl, transl = 0 in the pose), as
the official code does.  Scan vertices and cloud points get the part label of their nearest
registration vertex.
"""

import logging
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree
from torch import Tensor

from xavatar.body import PartLabel
from xavatar.body.base import BodyModel, BodyParams
from xavatar.data.params import read_take_params
from xavatar.data.xhumans import (
    Subject,
    Take,
    read_atlas_pkl,
    read_scan_pkl,
    rgbd_point_cloud,
    rgbd_view,
)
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
    reg_tree: cKDTree | None = None  # over the registration's vertices (anchors of samples)
    #: area-uniform scan surface samples coloured from the atlas: points (K, 3), colours
    #: (K, 3) in [0, 1], part labels (K,); None without UVs/atlas (colour samples are then
    #: scan vertices)
    color_pool: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None


class _Registered(NamedTuple):
    """One frame's translation-free registration, as both loaders need it."""

    take: Take
    frame: int
    transl: np.ndarray  # (3,) removed from the frame's observations
    cond: Tensor  # (C,)
    tfs: Tensor  # (J, 4, 4)
    params: BodyParams
    mesh: trimesh.Trimesh  # the posed registration
    tree: cKDTree  # over its vertices (part labels of observations, distances)


def _registered_frames(subject: Subject, split: str, body: BodyModel, every: int):
    """Every ``every``-th frame of each ``split`` take with its registration moved to the
    translation-free frame (transl = 0 in the pose), as the official code does."""
    faces = body.faces.numpy()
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
            reg_v = out.vertices[i].numpy()
            yield _Registered(take, f, transl[i].numpy(), cond[i], out.bone_transforms[i],
                              params[i], trimesh.Trimesh(reg_v, faces, process=False),
                              cKDTree(reg_v))  # fmt: skip


#: Shares of the colour samples per part (part-aware sampling): the official occupancy split
#: without its uniform points — the face and hands carry the detail that matters most.
COLOR_SHARES = {k: v for k, v in PART_SHARES.items() if k != "uniform"}
COLOR_PARTS = {"body": PartLabel.BODY, "face": PartLabel.FACE,
               "eyes_mouth": PartLabel.EYES_MOUTH, "left_hand": PartLabel.LEFT_HAND,
               "right_hand": PartLabel.RIGHT_HAND}  # fmt: skip
#: Colour samples per training frame drawn once from its textured surface (area-uniform, the
#: atlas at their interpolated UVs): a scan's vertices are ~1 cm apart, too coarse for stripes.
COLOR_POOL = 20_000


def surface_color_pool(mesh: trimesh.Trimesh, uvs: np.ndarray, atlas: np.ndarray, count: int,
                       seed: int) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """``count`` area-uniform points (count, 3) on ``mesh`` and their colours (count, 3) in
    [0, 1], bilinear from ``atlas`` at the barycentric blend of the per-vertex ``uvs`` (V, 2)."""
    from xavatar.render.raycast import sample_atlas

    pts, face = trimesh.sample.sample_surface(mesh, count, seed=seed)
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[face], pts)
    uv = (uvs[np.asarray(mesh.faces)[face]] * bary[:, :, None]).sum(1)
    colors = sample_atlas(atlas, uv) / 255.0
    return np.asarray(pts, np.float32), colors.astype(np.float32)


def load_frames(subject: Subject, split: str, body: BodyModel, every: int = 1) -> list[Frame]:
    frames = []
    labels = body.part_labels.numpy()
    for r in _registered_frames(subject, split, body, every):
        scan = read_scan_pkl(r.take.mesh_file(r.frame))
        v = scan.vertices - r.transl
        baked = r.take.scan_colors(r.frame, scan)
        colors = np.full((len(v), 3), 0.5) if baked is None else baked / 255.0
        _, nearest = r.tree.query(v)
        mesh = trimesh.Trimesh(v, scan.faces, process=False)
        pool = None
        if baked is not None:  # uvs and atlas are there
            atlas = read_atlas_pkl(r.take.atlas_file(r.frame))
            pts, cols = surface_color_pool(mesh, scan.uvs, atlas, COLOR_POOL, seed=r.frame)
            pool = (pts, cols, labels[r.tree.query(pts)[1]])
        frames.append(Frame(r.take.name, r.frame, r.cond, r.tfs, mesh, labels[nearest],
                            colors.astype(np.float32), r.mesh, labels, r.params,
                            r.tree, pool))  # fmt: skip
    if not frames:
        raise DataError(f"{subject.root}: no {split} frames")
    return frames


@dataclass
class PointBatch:
    """Samples of B frames: points (B, N, 3) deformed space, occupancy (B, N) in {0, 1},
    labels (N,) part labels or None; surface points (B, S, 3) with colours, normals, and the
    first ``normal_count`` of them on the face, the next ``level_count`` on the surface of every
    part (the level loss); anchors (B, N) and surface_anchors (B, S): each
    point's nearest registration vertex (the start of its correspondence search with
    ``TrainConfig.registration_starts``)."""

    points: Tensor
    occupancy: Tensor
    labels: Tensor | None
    surface: Tensor
    surface_colors: Tensor
    surface_normals: Tensor
    normal_count: int
    anchors: Tensor | None = None
    surface_anchors: Tensor | None = None
    level_count: int = 0


def _counts(total: int, uniform_fraction: float | None = None,
            shares: dict[str, int] = PART_SHARES) -> dict[str, int]:  # fmt: skip
    """Points per category of ``shares``; ``uniform_fraction`` overrides the official uniform
    share (if it has one) and the surface categories keep their relative shares."""
    shares = dict(shares)
    if uniform_fraction is not None and "uniform" in shares:
        rest = sum(v for k, v in shares.items() if k != "uniform")
        shares["uniform"] = rest * uniform_fraction / max(1e-9, 1 - uniform_fraction)
    scale = total / sum(shares.values())
    return {k: max(1, int(round(v * scale))) for k, v in shares.items()}


def _contains(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    return mesh.ray.contains_points(points) if len(points) else np.zeros(0, bool)


def sample_frame(frame: Frame, n: int, sigma: float, rng: np.random.Generator, part_aware: bool,
                 n_normal: int, n_color: int, uniform_fraction: float | None = None,
                 uniform_pad: float = 0.1, hands_from_scan: bool = False,
                 color_by_part: bool = True, n_level: int = 0):  # fmt: skip
    """Points, occupancy and labels for one frame (numpy).  Uniform points fill the scan's
    bounding box padded by ``uniform_pad`` (m).  Hand samples (part-aware only) lie around the
    registration's hand vertices with the registration's occupancy, as in X-Avatar, or with
    ``hands_from_scan`` around the scan's hand vertices with the scan's occupancy (when the
    registration is not trusted: pose optimisation).  ``n_level`` surface points (after the
    ``n_normal`` face points) lie on the surface the occupancy samples of their part come from:
    scan vertices, the registration's for hands (part-aware, in the colour shares)."""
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
    # surface points: face vertices first (normal loss), then colour samples (colour loss):
    # from the frame's textured-surface pool, else random vertices
    face_idx = np.flatnonzero(sl == PartLabel.FACE)
    normal_idx = rng.choice(face_idx if len(face_idx) else np.arange(len(sv)), n_normal)
    normals = np.asarray(frame.scan.vertex_normals)[normal_idx]
    if frame.color_pool is not None:
        pool_pts, pool_colors, pool_labels = frame.color_pool
        if part_aware and color_by_part:  # part-weighted like the occupancy samples (face 35 %)
            pick = []
            for key, k in _counts(n_color, shares=COLOR_SHARES).items():
                idx = np.flatnonzero(pool_labels == int(COLOR_PARTS[key]))
                pick.append(rng.choice(idx if len(idx) else np.arange(len(pool_pts)), k))
            pick = np.concatenate(pick)[:n_color]  # rounding: top up or cut to n_color
            pick = np.concatenate([pick, rng.integers(0, len(pool_pts), n_color - len(pick))])
        else:
            pick = rng.integers(0, len(pool_pts), n_color)
        color_pts, colors = pool_pts[pick], pool_colors[pick]
    else:
        pick = rng.integers(0, len(sv), n_color)
        color_pts, colors = sv[pick], frame.scan_colors[pick]
    level = _level_points(frame, n_level, rng, part_aware, hands_from_scan)
    surface = np.concatenate([sv[normal_idx], level, color_pts])
    surface_colors = np.concatenate([frame.scan_colors[normal_idx], np.zeros_like(level),
                                     colors])  # fmt: skip
    # only the face points have a normal loss: the others' normals are never read
    normals = np.concatenate([normals, np.zeros((n_level + n_color, 3))])
    return points, occupancy, labels, surface, surface_colors, normals


def _level_points(frame: Frame, n: int, rng: np.random.Generator, part_aware: bool,
                  hands_from_scan: bool) -> np.ndarray:  # fmt: skip
    """(n, 3) points on the frame's surface for the level loss (see :func:`sample_frame`)."""
    sv, sl = np.asarray(frame.scan.vertices), frame.scan_labels
    if n == 0:
        return np.zeros((0, 3))
    if not part_aware or n < len(COLOR_SHARES):  # too few for one point per part
        return sv[rng.integers(0, len(sv), n)]
    rv = np.asarray(frame.registration.vertices)
    counts = _counts(n, shares=COLOR_SHARES)
    counts["body"] += n - sum(counts.values())  # rounding: the largest share absorbs it
    pts = []
    for key, k in counts.items():
        lab = COLOR_PARTS[key]
        hand = lab in (PartLabel.LEFT_HAND, PartLabel.RIGHT_HAND) and not hands_from_scan
        source, labels = (rv, frame.reg_labels) if hand else (sv, sl)
        idx = np.flatnonzero(labels == int(lab))
        pts.append(source[rng.choice(idx if len(idx) else np.arange(len(source)), k)])
    return np.concatenate(pts)


def sample_batch(frames: list[Frame], n: int, sigma: float, rng, part_aware: bool, n_normal: int,
                 n_color: int, uniform_fraction: float | None = None, uniform_pad: float = 0.1,
                 hands_from_scan: bool = False, color_by_part: bool = True,
                 n_level: int = 0) -> PointBatch:  # fmt: skip
    parts = [sample_frame(f, n, sigma, rng, part_aware, n_normal, n_color, uniform_fraction,
                          uniform_pad, hands_from_scan, color_by_part, n_level)
             for f in frames]  # fmt: skip
    labels = parts[0][2]
    t = lambda k: torch.from_numpy(np.stack([p[k] for p in parts]).astype(np.float32))  # noqa: E731
    anchors = surface_anchors = None
    if all(f.reg_tree is not None for f in frames):
        anchors = _anchors([f.reg_tree for f in frames], [p[0] for p in parts])
        surface_anchors = _anchors([f.reg_tree for f in frames], [p[3] for p in parts])
    return PointBatch(t(0), t(1), None if labels is None else torch.from_numpy(labels), t(3), t(4),
                      t(5), n_normal, anchors, surface_anchors, n_level)  # fmt: skip


def _anchors(trees: list[cKDTree], points: list[np.ndarray]) -> Tensor:
    """(B, N) index of each point's nearest registration vertex, one tree per frame."""
    return torch.from_numpy(np.stack([tree.query(p)[1] for tree, p in zip(trees, points,
                                                                           strict=True)]))


def frame_bbox(frame: Frame, pad: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(frame.scan.vertices)
    return v.min(0) - pad, v.max(0) + pad


# ---- RGB-D point clouds (seed §2.6, reference §4.7) ----------------------------------------

#: Shares of the official RGB-D per-frame split (12,000 on-surface points: 4000 body, 4000
#: face, 2400 eyes/mouth, 800 + 800 hands snapped to the registration).
CLOUD_SHARES = {"body": 4000, "face": 4000, "eyes_mouth": 2400, "left_hand": 800,
                "right_hand": 800}  # fmt: skip
_CLOUD_PARTS = {"body": PartLabel.BODY, "face": PartLabel.FACE, "eyes_mouth": PartLabel.EYES_MOUTH,
                "left_hand": PartLabel.LEFT_HAND, "right_hand": PartLabel.RIGHT_HAND}  # fmt: skip
#: Frames whose cloud keeps fewer foreground points than this are refused.
MIN_CLOUD_POINTS = 100
#: Free-space points drawn once per frame (a pool the steps sample from), and how far (m)
#: from the registration they may lie (farther ones cannot constrain the avatar).
FREE_POOL = 4000
FREE_REACH = 0.3


@dataclass
class CloudFrame:
    """One RGB-D training frame (translation-free): the back-projected point cloud of its
    depth image — points (P, 3), normals (P, 3) estimated from the depth, colours (P, 3) in
    [0, 1], part labels (P,) — with the frame's pose: cond (C,), tfs (J, 4, 4)."""

    take: str
    frame: int
    cond: Tensor
    tfs: Tensor
    points: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    labels: np.ndarray
    registration: trimesh.Trimesh
    reg_labels: np.ndarray  # (V,)
    nearest_vertex: np.ndarray  # (P,) each point's nearest registration vertex
    params: BodyParams | None = None
    free: np.ndarray | None = None  # (F, 3) points the depth shows to be empty


def load_cloud_frames(subject: Subject, split: str, body: BodyModel, every: int = 1,
                      max_distance: float = 0.15, free_space: bool = False,
                      seed: int = 0) -> list[CloudFrame]:  # fmt: skip
    """The RGB-D frames of ``split``: each frame's colour + depth + camera back-projected
    (:func:`xavatar.data.xhumans.rgbd_point_cloud`, cached outside the dataset), background
    points farther than ``max_distance`` (m) from the registration dropped.  With
    ``free_space`` each frame also gets a pool of :data:`FREE_POOL` points its depth image
    shows to be empty (:func:`xavatar.render.backproject.free_space_points`, drawn with
    ``seed``), within :data:`FREE_REACH` of the registration."""
    from xavatar.render.backproject import free_space_points

    frames = []
    labels = body.part_labels.numpy()
    for r in _registered_frames(subject, split, body, every):
        points, colors, normals = rgbd_point_cloud(r.take, r.frame)
        points = points - r.transl
        dist, nearest = r.tree.query(points)
        keep = dist <= max_distance
        if keep.sum() < MIN_CLOUD_POINTS:
            raise DataError(
                f"{r.take.path} frame {r.frame}: {int(keep.sum())} of {len(points)} depth points "
                f"lie within {max_distance} m of the registration (is the depth in metres and "
                "the camera that of this frame?)"
            )
        free = None
        if free_space:
            depth, cam = rgbd_view(r.take, r.frame)
            rng = np.random.default_rng([seed, len(frames)])
            free = free_space_points(depth, cam, FREE_POOL, rng) - r.transl
            near = r.tree.query(free, distance_upper_bound=FREE_REACH)[0]
            free = free[np.isfinite(near)].astype(np.float32)
        frames.append(CloudFrame(
            r.take.name, r.frame, r.cond, r.tfs, points[keep].astype(np.float32),
            normals[keep].astype(np.float32), (colors[keep] / 255.0).astype(np.float32),
            labels[nearest[keep]], r.mesh, labels, nearest[keep], r.params, free,
        ))  # fmt: skip
    if not frames:
        raise DataError(f"{subject.root}: no {split} frames")
    return frames


@dataclass
class CloudBatch:
    """On-surface samples of B RGB-D frames: points (B, N, 3) deformed space, their normals
    (B, N, 3) and colours (B, N, 3), weights (B, N) in {0, 1} (0: a part that frame does not
    show, sampled only to keep the batch rectangular), labels (N,) part labels or None."""

    points: Tensor
    normals: Tensor
    colors: Tensor
    weights: Tensor
    labels: Tensor | None
    free: Tensor | None = None  # (B, F, 3) free-space points (deformed space)
    anchors: Tensor | None = None  # (B, N) each point's nearest registration vertex


def sample_cloud_frame(frame: CloudFrame, n: int, rng: np.random.Generator, part_aware: bool,
                       hands_from_cloud: bool = False):  # fmt: skip
    """Points, normals, colours, weights, labels and nearest registration vertices (numpy) for
    one RGB-D frame.

    Part-aware (X-Avatar): the official shares per part (:data:`CLOUD_SHARES`); hand points
    are the registration vertices nearest to the observed hand points (position and normal
    from the registration, colour from the cloud), as in X-Avatar — or with
    ``hands_from_cloud`` the observed points themselves (pose optimisation).  A part the frame
    does not show gets weight 0.  Otherwise (PINA/SNARF-style): ``n`` random cloud points."""
    if not part_aware:
        idx = rng.integers(0, len(frame.points), n)
        return (frame.points[idx], frame.normals[idx], frame.colors[idx],
                np.ones(n, np.float32), None, frame.nearest_vertex[idx])  # fmt: skip
    counts = _counts(n, None, CLOUD_SHARES)
    reg = frame.registration
    chunks = []
    for key, lab in _CLOUD_PARTS.items():
        k = counts[key]
        idx = np.flatnonzero(frame.labels == lab)
        weight = np.float32(len(idx) > 0)
        pick = rng.choice(idx if len(idx) else np.arange(len(frame.points)), k)
        pts, nrm = frame.points[pick], frame.normals[pick]
        vi = frame.nearest_vertex[pick]
        if lab in (PartLabel.LEFT_HAND, PartLabel.RIGHT_HAND) and not hands_from_cloud:
            pts = np.asarray(reg.vertices)[vi]
            nrm = np.asarray(reg.vertex_normals)[vi]
        chunks.append((pts, nrm, frame.colors[pick], np.full(k, weight), np.full(k, int(lab)),
                       vi))  # fmt: skip
    return tuple(np.concatenate([c[j] for c in chunks]) for j in range(6))


def sample_cloud_batch(
    frames: list[CloudFrame], n: int, rng, part_aware: bool, hands_from_cloud: bool = False,
    free_points: int = 0,
) -> CloudBatch:  # fmt: skip
    """``n`` on-surface samples per frame (:func:`sample_cloud_frame`) and ``free_points``
    from each frame's free-space pool (the frames must have been loaded with one)."""
    parts = [sample_cloud_frame(f, n, rng, part_aware, hands_from_cloud) for f in frames]
    t = lambda k: torch.from_numpy(np.stack([p[k] for p in parts]).astype(np.float32))  # noqa: E731
    labels = parts[0][4]
    free = None
    if free_points:
        if any(f.free is None or not len(f.free) for f in frames):
            raise DataError("free-space samples need frames loaded with free_space=True")
        free = torch.from_numpy(np.stack([f.free[rng.integers(0, len(f.free), free_points)]
                                          for f in frames]))  # fmt: skip
    anchors = torch.from_numpy(np.stack([p[5] for p in parts]).astype(np.int64))
    return CloudBatch(t(0), t(1), t(2), t(3),
                      None if labels is None else torch.from_numpy(labels), free,
                      anchors)  # fmt: skip
