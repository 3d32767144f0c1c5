"""Per-vertex clothing offsets fitted to a subject's train scans (seconds): the SMPLX+D
baseline's model (:mod:`xavatar.methods.smplx_d`), and the clothed start of the neural
avatars' ``displaced`` geometry prior (:class:`xavatar.model.prior.BodySDFPrior` over
:func:`canonical_displaced_vertices`).

Fitting: per training frame every posed registration vertex is matched to its closest point on
the scan surface; the offset is rotated back to rest space with the vertex's blended rotation
and averaged over frames (offsets longer than ``max_offset`` — a vertex whose closest scan
point belongs to another limb — are left out of that frame's mean).
"""

from typing import NamedTuple

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from xavatar.body.base import BodyModel
from xavatar.data.params import read_take_params
from xavatar.data.xhumans import Subject, read_scan_pkl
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
    with torch.no_grad():
        cano = body(body.canonical_params())
        cano_v = cano.vertices[0].double()
        cano_rot = vertex_rotations(body, cano.rest_transforms)[0].double()
    out = []
    current, params = None, None
    for take, i in spread_frames(subject, frames, split):
        if take is not current:  # the picks come take by take: read each take's params once
            current, params = take, read_take_params(take, body)
        with torch.no_grad():
            posed = body(params[i : i + 1])
            v = posed.vertices[0].double()
            rot = vertex_rotations(body, posed.rest_transforms)[0].double()
        scan = read_scan_pkl(take.mesh_file(take.frames[i]))
        x = torch.from_numpy(np.asarray(scan.vertices, np.float64))
        nearest = torch.from_numpy(cKDTree(v.numpy()).query(x.numpy())[1])
        rest = torch.linalg.solve(rot[nearest], (x - v[nearest])[..., None])
        xc = cano_v[nearest] + (cano_rot[nearest] @ rest)[..., 0]
        out.append((xc.numpy().astype(np.float32), np.asarray(scan.faces, np.int64)))
    return out


def canonical_clouds(
    frames: list, body: BodyModel, count: int = 12, hand_labels: tuple[int, ...] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The ``clouds`` geometry prior's oriented points: the depth clouds of ``count`` RGB-D
    train frames (:class:`xavatar.train.data.CloudFrame`, translation-free), evenly spread
    over ``frames``, carried into the canonical pose as :func:`canonical_scans` carries scan
    vertices (along each point's nearest posed registration vertex; normals rotate with it)
    and fused → points (P, 3), unit normals (P, 3).

    One view per frame sees one side of the person; a take that turns in front of the camera
    shows every side over its frames, so the fused cloud covers what a scan would.  Hand
    points (part labels in ``hand_labels``) are replaced by the canonical body's hand
    vertices: the depth is a few pixels wide there, and the training's hand samples are the
    registration's vertices too."""
    if not frames:
        raise ValueError("no frames to carry")
    with torch.no_grad():
        cano = body(body.canonical_params())
        cano_v = cano.vertices[0].double()
        cano_rot = vertex_rotations(body, cano.rest_transforms)[0].double()
    pick = np.unique(np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int))
    points, normals = [], []
    for k in pick:
        f = frames[k]
        keep = ~np.isin(f.labels, hand_labels or ())
        with torch.no_grad():
            rot = vertex_rotations(body, body(f.params).rest_transforms)[0].double()
        v = torch.from_numpy(np.asarray(f.registration.vertices, np.float64))
        nearest = torch.from_numpy(f.nearest_vertex[keep])
        x = torch.from_numpy(f.points[keep].astype(np.float64))
        n = torch.from_numpy(f.normals[keep].astype(np.float64))
        carry = cano_rot[nearest] @ torch.linalg.inv(rot[nearest])
        points.append((cano_v[nearest] + (carry @ (x - v[nearest])[..., None])[..., 0]).numpy())
        normals.append((carry @ n[..., None])[..., 0].numpy())
    if hand_labels is not None:  # the canonical body's own hands
        labels = body.part_labels.numpy()
        hands = np.isin(labels, hand_labels)
        mesh = trimesh.Trimesh(cano_v.numpy(), body.faces.numpy(), process=False)
        points.append(cano_v.numpy()[hands])
        normals.append(np.asarray(mesh.vertex_normals)[hands])
    p, n = np.concatenate(points), np.concatenate(normals)
    n = n / np.linalg.norm(n, axis=1, keepdims=True).clip(1e-12)
    return p.astype(np.float32), n.astype(np.float32)
