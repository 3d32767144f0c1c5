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
        nearest = torch.from_numpy(cKDTree(v.numpy()).query(x.numpy())[1])
        rest = torch.linalg.solve(rot[nearest], (x - v[nearest])[..., None])
        xc = cano_v[nearest] + (cano_rot[nearest] @ rest)[..., 0]
        out.append((xc.numpy().astype(np.float32), np.asarray(scan.faces, np.int64)))
    return out


#: Truncation (m) of the ``depth`` prior's fused projective distances.
DEPTH_TRUNCATION = 0.03
#: Invalid depth pixels at least this far (pixels) from a valid one are background (free
#: space); nearer ones are holes in the person's depth and say nothing.
BACKGROUND_MARGIN_PX = 4
#: Cell (m) of the regular canonical grid on which the ``depth`` prior fuses the depth.
FUSION_CELL = 0.01


def fused_depth_surface(subject: Subject, body: BodyModel, frames: int = 12,
                        hand_labels: tuple[int, ...] = (), truncation: float = DEPTH_TRUNCATION,
                        cell: float = FUSION_CELL) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The ``depth`` geometry prior's surface (RGB-D): ``frames`` train depth images, evenly
    spread over the split, fused in the canonical pose → a closed mesh (vertices (N, 3),
    faces (F, 3)), the clothed person without hands (the prior joins it with the naked body).

    Volumetric fusion (Curless & Levoy 1996) through the registration, on a regular grid of
    ``cell`` over the canonical body: each cell centre x goes forward into a frame along its
    nearest canonical body vertex i (the inverse of :func:`canonical_scans`' carry,
    x_p = v_i + R_i R_c,i⁻¹ (x − c_i)) and is projected into that frame's depth image.  It
    votes there with the projective distance D − z, truncated to ±``truncation``, where it
    lies in front of or near the observed surface, and with +``truncation`` (empty) where it
    falls on background; farther behind the surface it does not vote (a point behind the
    front of the body may be outside its back: counting it as inside inflates every limb).
    A cell's value is the **median** vote — a majority on inside, as the scans prior's
    median: a frame whose carry put the skirt elsewhere does not enter.  A cell without
    votes is inside when it lies in an enclosed interior, a hole of its horizontal slice's
    inside mask (the skirt's interior, behind the cloth in every view, is a hole in its
    ring; the space under a foot or behind the back is not), else empty.  Cells whose
    nearest body vertex is a hand's (``hand_labels``) are empty: the depth is a few pixels
    wide there, and the training's hand samples are the registration's vertices too.  The
    surface is the fused values' zero level (marching cubes); the prior measures true
    distances to it (a projective distance is flat inside and no SDF for the eikonal term)."""
    from scipy.ndimage import binary_fill_holes, distance_transform_edt
    from skimage.measure import marching_cubes

    from xavatar.data.xhumans import rgbd_view
    from xavatar.render.backproject import valid_depth

    cano_v, cano_rot, picks = _vertex_frames(subject, body, frames)
    cano_v = cano_v.numpy()
    picks = list(picks)
    lo, hi = cano_v.min(0) - 0.1, cano_v.max(0) + 0.1
    axes = [np.arange(lo[c], hi[c], cell) for c in range(3)]
    shape = tuple(len(a) for a in axes)
    cells = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    nearest = cKDTree(cano_v).query(cells, workers=-1)[1]
    votes = np.full((len(picks), len(cells)), np.nan, np.float32)
    for k, (take, i, v, rot) in enumerate(picks):
        depth, camera = rgbd_view(take, take.frames[i])
        valid = valid_depth(depth)
        background = distance_transform_edt(~valid) >= BACKGROUND_MARGIN_PX
        depth = np.where(valid, depth, 0.0)
        carry = (rot @ torch.linalg.inv(cano_rot)).numpy()  # (V, 3, 3) canonical → posed
        v = v.numpy()
        for chunk in np.array_split(np.arange(len(cells)), max(len(cells) // 500_000, 1)):
            n = nearest[chunk]
            xp = v[n] + np.einsum("nij,nj->ni", carry[n], cells[chunk] - cano_v[n])
            uv, z = camera.project(xp)
            px, py = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
            seen = (px >= 0) & (py >= 0) & (px < camera.width) & (py < camera.height) & (z > 0)
            px, py = np.where(seen, px, 0), np.where(seen, py, 0)
            d = depth[py, px] - z
            near = seen & (depth[py, px] > 0) & (d >= -truncation)
            votes[k, chunk[near]] = np.minimum(d[near], truncation)
            votes[k, chunk[seen & background[py, px]]] = truncation
    voted = np.isfinite(votes).any(0)
    fused = np.full(len(cells), np.nan, np.float32)
    fused[voted] = np.nanmedian(votes[:, voted], axis=0)
    del votes
    inside = (fused < 0).reshape(shape)
    # y is up in the canonical pose: enclosed interiors are holes of horizontal slices
    enclosed = np.stack([binary_fill_holes(inside[:, j]) for j in range(shape[1])], 1)
    fused[~voted] = np.where(enclosed.reshape(-1)[~voted], -truncation, truncation)
    fused[np.isin(body.part_labels.numpy()[nearest], hand_labels)] = truncation
    grid = fused.reshape(shape)
    grid[[0, -1]], grid[:, [0, -1]], grid[:, :, [0, -1]] = truncation, truncation, truncation
    if not (grid < 0).any():
        raise DataError(f"{subject.root}: no train depth image shows a surface where the "
                        "registrations put the body (are the cameras those of the frames?)")
    verts, faces, _, _ = marching_cubes(grid, 0.0, spacing=(cell,) * 3)
    return (verts + lo).astype(np.float32), faces.astype(np.int64)  # outward (values rise)
