"""Per-vertex clothing offsets fitted to a subject's train scans (seconds): the SMPLX+D
baseline's model (:mod:`xavatar.methods.smplx_d`), and the clothed start of the neural
avatars' ``displaced`` geometry prior (:class:`xavatar.model.prior.BodySDFPrior` over
:func:`canonical_displaced_vertices`).

Fitting: per training frame every posed registration vertex is matched to its closest point on
the scan surface; the offset is rotated back to rest space with the vertex's blended rotation
and averaged over frames (offsets longer than ``max_offset`` — a vertex whose closest scan
point belongs to another limb — are left out of that frame's mean).

Also the surfaces of the clothed geometry priors that are no offsets of body vertices: train
scans carried into the canonical pose (``scans``, :func:`canonical_scans`) and train depth
images fused there (``depth``, RGB-D, :func:`fused_depth_surface`).
"""

from typing import NamedTuple

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from xavatar.body.base import BodyModel
from xavatar.data.params import read_take_params
from xavatar.data.xhumans import Subject, read_scan_pkl
from xavatar.errors import DataError
from xavatar.model.displaced import DisplacedBody, vertex_rotations
from xavatar.progress import Progress


class Displacements(NamedTuple):
    """Per-vertex fit over the train frames."""

    offsets: np.ndarray  # (V, 3) mean rest-space offset (m)
    colors: np.ndarray  # (V, 3) mean scan colour in [0, 1]
    frames: np.ndarray  # (V,) frames that matched the vertex
    spread: np.ndarray  # (V,) RMS deviation (m) of the frames' offsets from their mean


def fit_displacements(
    subject: Subject,
    body: BodyModel,
    split: str = "train",
    max_offset: float = 0.1,
    every: int = 1,
) -> Displacements:
    """Mean rest-space offsets, colours, frame counts and offset spread per vertex."""
    n = body.num_vertices
    sum_d = np.zeros((n, 3))
    sum_sq = np.zeros(n)
    sum_c = np.zeros((n, 3))
    count = np.zeros(n)
    takes = subject.all_takes(split)
    total = sum(len(t.frames[::every]) for t in takes)
    bar = Progress(desc="smplx-d fit", total=total, unit="frame")
    for take in takes:
        params = read_take_params(take, body)
        with torch.no_grad():
            out = body(params)
            rot = vertex_rotations(body, out.rest_transforms).double()
        for i, frame in enumerate(take.frames):
            if i % every:
                continue
            scan = read_scan_pkl(take.mesh_file(frame))
            mesh = trimesh.Trimesh(scan.vertices, scan.faces, process=False)
            v = out.vertices[i].double().numpy()
            closest, dist, _ = trimesh.proximity.closest_point(mesh, v)
            ok = dist < max_offset
            d_posed = torch.from_numpy(closest - v)
            d_rest = torch.linalg.solve(rot[i], d_posed[..., None])[..., 0].numpy()
            sum_d[ok] += d_rest[ok]
            sum_sq[ok] += (d_rest[ok] ** 2).sum(1)
            count += ok
            colors = take.scan_colors(frame, scan)
            if colors is not None:
                nearest = cKDTree(scan.vertices).query(closest)[1]
                sum_c[ok] += colors[nearest[ok]] / 255.0
            else:
                sum_c[ok] += 0.5
            bar.update(1)
    bar.close()
    seen = np.maximum(count, 1)[:, None]
    offsets = np.where(count[:, None] > 0, sum_d / seen, 0.0)
    colors = np.where(count[:, None] > 0, sum_c / seen, 0.5)
    spread = np.sqrt(np.maximum(sum_sq / seen[:, 0] - (offsets**2).sum(1), 0))
    return Displacements(offsets.astype(np.float32), colors.astype(np.float32),
                         count.astype(np.int32), spread.astype(np.float32))  # fmt: skip


def canonical_displaced_vertices(body: BodyModel, offsets: np.ndarray) -> np.ndarray:
    """The displaced body (body model + rest-space ``offsets`` (V, 3)) in the canonical pose:
    vertices (V, 3) in the frame of ``body.canonical_vertices``."""
    model = DisplacedBody(body, torch.as_tensor(offsets), torch.zeros(body.num_vertices, 3))
    with torch.no_grad():
        return model(body.canonical_params())[0].cpu().numpy()


def smooth_on_mesh(values: np.ndarray, faces: np.ndarray, iterations: int) -> np.ndarray:
    """``iterations`` steps of uniform Laplacian smoothing of per-vertex values (V, C) over the
    mesh's edges (each vertex → the mean of itself and its neighbours)."""
    if iterations <= 0:
        return values
    n = len(values)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges = np.concatenate([edges, edges[:, ::-1]])
    degree = np.bincount(edges[:, 0], minlength=n) + 1.0
    out = values.astype(np.float64)
    for _ in range(iterations):
        total = out.copy()
        for c in range(out.shape[1]):
            total[:, c] += np.bincount(edges[:, 0], out[edges[:, 1], c], minlength=n)
        out = total / degree[:, None]
    return out.astype(values.dtype)


def spread_frames(subject: Subject, frames: int, split: str = "train") -> list[tuple]:
    """``frames`` (take, index in take.frames) pairs evenly spread over a split's frames."""
    pairs = [(t, f) for t in subject.all_takes(split) for f in range(len(t.frames))]
    if not pairs:
        raise ValueError(f"the {split} split has no frames")
    pick = np.unique(np.linspace(0, len(pairs) - 1, min(frames, len(pairs))).round().astype(int))
    return [pairs[k] for k in pick]


def _vertex_frames(subject: Subject, body: BodyModel, frames: int, split: str = "train"):
    """The canonical body's vertices c (V, 3) and blended rotations R_c (V, 3, 3), float64,
    and an iterator over ``frames`` picks of :func:`spread_frames`: (take, index in take,
    posed vertices v (V, 3), their rotations R (V, 3, 3)) — what the priors' carries between
    the canonical and a posed frame need.  Each take's params are read once."""
    with torch.no_grad():
        cano = body(body.canonical_params())
        cano_v = cano.vertices[0].double()
        cano_rot = vertex_rotations(body, cano.rest_transforms)[0].double()

    def posed():
        current, params = None, None
        for take, i in spread_frames(subject, frames, split):
            if take is not current:  # the picks come take by take
                current, params = take, read_take_params(take, body)
            with torch.no_grad():
                out = body(params[i : i + 1])
                rot = vertex_rotations(body, out.rest_transforms)[0].double()
            yield take, i, out.vertices[0].double(), rot

    return cano_v, cano_rot, posed()


def _carry_to_canonical(x: torch.Tensor, v: torch.Tensor, rot: torch.Tensor,
                        cano_v: torch.Tensor, cano_rot: torch.Tensor,
                        directions: torch.Tensor | None = None):  # fmt: skip
    """Posed points x (N, 3) → canonical points (N, 3), float64 tensors, each along its nearest
    posed vertex i: x_c = c_i + R_c,i R_i⁻¹ (x − v_i) (``v`` (V, 3) posed, ``rot`` (V, 3, 3)
    their blended rotations, ``cano_*`` the canonical body's).  ``directions`` (N, 3) (normals)
    turn with the same linear map and are renormalised.  Returns (points, directions or None,
    nearest vertex (N,))."""
    nearest = torch.from_numpy(cKDTree(v.numpy()).query(x.numpy(), workers=-1)[1])
    carry = cano_rot[nearest] @ torch.linalg.inv(rot[nearest])  # (N, 3, 3)
    xc = cano_v[nearest] + (carry @ (x - v[nearest])[..., None])[..., 0]
    if directions is None:
        return xc, None, nearest
    d = (carry @ directions[..., None])[..., 0]
    return xc, d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12), nearest


def canonical_scans(subject: Subject, body: BodyModel, frames: int = 6,
                    split: str = "train") -> list[tuple[np.ndarray, np.ndarray]]:  # fmt: skip
    """``frames`` train scans, evenly spread over the split, carried into the canonical pose:
    [(vertices (N, 3), faces (F, 3))], the ``scans`` geometry prior's surfaces.

    Each scan vertex follows its nearest posed registration vertex i: its offset from v_i is
    rotated back to rest space with the vertex's blended rotation (as the offsets above) and
    then forward with that vertex's canonical rotation, x_c = c_i + R_c,i R_i⁻¹ (x − v_i).
    That is the training's registration start (the nearest posed body vertex's inverse
    transform), so the prior starts where the correspondence search does.  Unlike offsets,
    this keeps geometry that is no displacement of a body vertex — a skirt that bridges the
    legs stays one surface, stretched across the star pose's open legs.  The mesh keeps its
    connectivity, so a carried scan may overlap itself (the prior's winding numbers allow it).
    """
    cano_v, cano_rot, picks = _vertex_frames(subject, body, frames, split)
    out = []
    for take, i, v, rot in picks:
        scan = read_scan_pkl(take.mesh_file(take.frames[i]))
        x = torch.from_numpy(np.asarray(scan.vertices, np.float64))
        xc, _, _ = _carry_to_canonical(x, v, rot, cano_v, cano_rot)
        out.append((xc.numpy().astype(np.float32), np.asarray(scan.faces, np.int64)))
    return out


#: Cell (m) of the regular canonical grid on which the ``depth`` prior's indicator is solved.
FUSION_CELL = 0.01
#: σ (cells) of the Gaussian that spreads the carried depth normals over the grid.
FUSION_SMOOTHING = 1.0
#: Margin (m) of the fusion grid around the canonical body (the FFT's solution is periodic).
FUSION_MARGIN = 0.15


def fused_depth_surface(
    subject: Subject,
    body: BodyModel,
    frames: int = 12,
    hand_labels: tuple[int, ...] = (),
    cell: float = FUSION_CELL,
    smoothing: float = FUSION_SMOOTHING,
) -> tuple[np.ndarray, np.ndarray]:
    """The ``depth`` geometry prior's surface (RGB-D): ``frames`` train depth images, evenly
    spread over the split, fused in the canonical pose → a closed mesh (vertices (N, 3),
    faces (F, 3)), the clothed person without hands (the prior joins it with the naked body).

    Each frame's point cloud (:func:`~xavatar.data.xhumans.rgbd_point_cloud`, the one training
    reads: normals from the depth's local neighbourhood, facing the camera) is carried into the
    canonical pose as :func:`canonical_scans` carries a scan — every point along its nearest
    posed registration vertex, its normal turned with the same map — so the depth prior
    starts where the scans prior and the correspondence search do.  The carried oriented
    points of all frames bound one solid: its indicator is solved on a grid of ``cell`` over
    the canonical body (:func:`~xavatar.ops.poisson.poisson_indicator`, Gaussian σ
    ``smoothing`` cells) and meshed at its iso level (marching cubes).

    Why Poisson and not a projective fusion (Curless & Levoy 1996, this function's first
    form): a canonical cell carried forward along its nearest *canonical* vertex is not where
    the backward carry puts the surface, so between the legs the skirt's back was voted empty
    (the quick RGB-D demo's subject, y −0.3..−0.2 m: 1471 of the scans prior's 4080 inside
    cells; Poisson 3782, with 1049 more outside them where the open hem is closed).

    Points nearest a hand's vertex (``hand_labels``) are dropped and cells nearest one are
    empty: the depth is a few pixels wide there, and the training's hand samples are the
    registration's vertices too.  Only solids that reach within a cell of the body are kept
    (the solution is global: stray points may close a blob of their own)."""
    from scipy.ndimage import label
    from skimage.measure import marching_cubes

    from xavatar.data.xhumans import rgbd_point_cloud
    from xavatar.ops.poisson import poisson_indicator

    cano_v, cano_rot, picks = _vertex_frames(subject, body, frames)
    labels = body.part_labels.numpy()
    points, normals = [], []
    for take, i, v, rot in picks:
        x, _, n = rgbd_point_cloud(take, take.frames[i])
        x, n = (torch.from_numpy(np.asarray(a, np.float64)) for a in (x, n))
        xc, nc, nearest = _carry_to_canonical(x, v, rot, cano_v, cano_rot, n)
        keep = ~np.isin(labels[nearest.numpy()], hand_labels)
        points.append(xc.numpy()[keep])
        normals.append(nc.numpy()[keep])
    points, normals = np.concatenate(points), np.concatenate(normals)
    cano = cano_v.numpy()
    if len(points) == 0:
        raise DataError(f"{subject.root}: the train depth images hold no point off the hands")
    lo = cano.min(0) - FUSION_MARGIN
    shape = tuple(int(np.ceil(e / cell)) + 1 for e in cano.max(0) + FUSION_MARGIN - lo)
    chi, iso = poisson_indicator(points, normals, lo, cell, shape, smoothing)
    grid = chi - iso  # < 0 inside
    border = np.concatenate([grid[[0, -1]].ravel(), grid[:, [0, -1]].ravel(),
                             grid[:, :, [0, -1]].ravel()])  # fmt: skip
    if np.median(border) <= 0:  # the far field reads as inside: the normals point inward
        raise DataError(f"{subject.root}: the train depth points' normals point into the body "
                        "(are render/cameras.npz's extrinsics world → camera?)")
    nodes = np.stack(np.meshgrid(*[lo[c] + cell * np.arange(shape[c]) for c in range(3)],
                                 indexing="ij"), -1).reshape(-1, 3)  # fmt: skip
    distance, nearest = cKDTree(cano).query(nodes, workers=-1)
    flat = grid.reshape(-1)  # a view
    hand = np.isin(labels[nearest], hand_labels)
    flat[hand] = np.abs(flat[hand])
    solids, _ = label(grid < 0)
    on_body = np.unique(solids.reshape(-1)[(distance < cell) & (flat < 0)])
    stray = (solids > 0) & ~np.isin(solids, on_body)
    grid[stray] = np.abs(grid[stray])
    grid[[0, -1]], grid[:, [0, -1]], grid[:, :, [0, -1]] = 1.0, 1.0, 1.0
    if not (grid < 0).any():
        raise DataError(f"{subject.root}: no train depth image shows a surface where the "
                        "registrations put the body (are the cameras those of the frames?)")
    verts, faces, _, _ = marching_cubes(grid, 0.0, spacing=(cell,) * 3)
    return (verts + lo).astype(np.float32), faces.astype(np.int64)  # outward (values rise)
