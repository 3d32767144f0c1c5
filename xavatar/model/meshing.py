"""Mesh extraction from the canonical occupancy field: multi-resolution marching cubes.

The field is evaluated on a coarse grid first; only cells whose corners straddle (or come
near) the iso-level are refined, level by level, up to the target resolution — the empty-space
skipping that keeps extraction cheap (X-Avatar uses MISE for the same purpose).  Marching cubes
(scikit-image) runs once on the finest grid; untouched cells take the interpolated coarse values.
"""

from collections.abc import Callable

import numpy as np
import torch
from skimage import measure
from torch.nn import functional as F


def extract_mesh(
    field: Callable[[torch.Tensor], torch.Tensor],
    bbox_min: np.ndarray,
    bbox_max: np.ndarray,
    resolution: int = 256,
    coarse: int = 32,
    batch: int = 100_000,
    band: float = 2.0,
    max_closure: int = 64,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Iso-surface (level 0) of ``field(points (N, 3)) → logits (N,)`` inside the box.

    Returns vertices (V, 3), faces (F, 3) and the number of field evaluations.  ``band``: cells
    whose |logit| at the coarser level is below ``band`` (or change sign) are refined.  The
    grids halve from ``resolution`` down to the first below 2 × ``coarse`` (32 → 64 → 128 → 256).
    On the finest grid, wherever the sign changes along a grid edge with an end that holds an
    interpolated value, that end is evaluated too (up to ``max_closure`` rounds, until no such
    edge is left), so every cell the surface crosses has its corners from the field.
    """
    lo, hi = np.asarray(bbox_min, float), np.asarray(bbox_max, float)
    evaluations = 0

    def evaluate(idx: np.ndarray, res: int) -> np.ndarray:
        nonlocal evaluations
        pts = lo + idx / (res - 1) * (hi - lo)
        out = np.empty(len(pts), np.float32)
        with torch.no_grad():
            for s in range(0, len(pts), batch):
                chunk = torch.from_numpy(pts[s : s + batch].astype(np.float32))
                out[s : s + batch] = field(chunk).float().cpu().numpy()
        evaluations += len(pts)
        return out

    # the levels halve down from the target (256 → 128 → 64 → 32), so that the finest band
    # is evaluated once (a 2r − 1 ladder from the coarse grid would end 249 → 256: twice)
    levels = [resolution]
    while (levels[-1] + 1) // 2 >= coarse:
        levels.append((levels[-1] + 1) // 2)
    res = levels.pop()
    grid = np.stack(np.meshgrid(*(np.arange(res),) * 3, indexing="ij"), -1).reshape(-1, 3)
    values = evaluate(grid.astype(float), res).reshape(res, res, res)
    while levels:
        new_res = levels.pop()
        up = F.interpolate(torch.from_numpy(values)[None, None], size=(new_res,) * 3,
                           mode="trilinear", align_corners=True)[0, 0].numpy()  # fmt: skip
        # refine near the surface: a mask of small |value| on the coarse grid, dilated by a
        # cell except towards the finest grid, where the closure below finds what it misses
        near = torch.from_numpy((np.abs(values) < band).astype(np.float32))[None, None]
        if levels:
            near = F.max_pool3d(near, 3, stride=1, padding=1)
        mask = F.interpolate(near, size=(new_res,) * 3, mode="nearest")[0, 0].numpy() > 0
        idx = np.argwhere(mask)
        if len(idx):
            up[mask] = evaluate(idx.astype(float), new_res)
        values, res = up, new_res
        if not levels:  # the grid marching cubes runs on: no interpolated corner on a crossing
            for _ in range(max_closure):
                todo = _crossing_nodes(values) & ~mask
                if not todo.any():
                    break
                values[todo] = evaluate(np.argwhere(todo).astype(float), res)
                mask |= todo
    if values.max() <= 0 or values.min() >= 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), evaluations
    verts, faces, _, _ = measure.marching_cubes(values, level=0.0)
    verts = lo + verts / (res - 1) * (hi - lo)
    # occupancy grows inward: flip winding so normals point out
    return verts.astype(np.float32), faces[:, ::-1].astype(np.int64).copy(), evaluations


def _crossing_nodes(values: np.ndarray) -> np.ndarray:
    """(R, R, R) bool: grid nodes at an end of a grid edge along which ``values`` change sign."""
    inside = values > 0
    out = np.zeros_like(inside)
    for axis in range(3):
        a = [slice(None)] * 3
        b = [slice(None)] * 3
        a[axis], b[axis] = slice(None, -1), slice(1, None)
        change = inside[tuple(a)] != inside[tuple(b)]
        out[tuple(a)] |= change
        out[tuple(b)] |= change
    return out


def largest_component(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keep the largest connected component (by face count), as X-Avatar does."""
    import trimesh

    if len(faces) == 0:
        return vertices, faces
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    parts = mesh.split(only_watertight=False)
    if len(parts) <= 1:
        return vertices, faces
    best = max(parts, key=lambda m: len(m.faces))
    return np.asarray(best.vertices, np.float32), np.asarray(best.faces, np.int64)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) of a triangle mesh (outward for the
    counter-clockwise faces marching cubes gives)."""
    tri = vertices[faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2·area
    # each face's normal added to its three vertices (bincount: a single pass, unlike add.at)
    idx = faces.reshape(-1)
    n = np.stack([np.bincount(idx, np.repeat(face_n[:, c], 3), minlength=len(vertices))
                  for c in range(3)], axis=1)  # fmt: skip
    return (n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)).astype(np.float32)


def _signed_xy_area2(tri: np.ndarray) -> np.ndarray:
    """Twice the signed xy-projected area of triangles (F, 3, 3): > 0 where a face looks +z."""
    ab, ac = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    return ab[:, 0] * ac[:, 1] - ab[:, 1] * ac[:, 0]


class WindingNumber:
    """Winding numbers of a closed triangle mesh (V, 3) / (F, 3), for repeated queries.

    Counted along a ray from each query point in +z: every triangle the ray crosses adds +1
    where it faces +z (the ray leaves through it) and −1 where it faces −z.  Exact for a closed
    mesh, self-intersecting ones included — inside one sheet 1, inside two overlapping sheets 2,
    outside 0 — which a parity test (trimesh's ``contains``) is not: it calls the overlap of two
    sheets outside.  Triangles are bucketed once on an xy grid, so each point tests only the
    few whose xy bounding box covers its cell; points are jittered by 1e-7 m in xy so that no
    ray runs exactly through an edge.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        tri = np.asarray(vertices, np.float64)[np.asarray(faces)]  # (F, 3, 3)
        self.a, self.b, self.c = tri[:, 0], tri[:, 1], tri[:, 2]
        self.nz = _signed_xy_area2(tri)  # > 0 where the face looks towards +z
        self.empty = len(tri) == 0
        if self.empty:
            return
        lo_xy, hi_xy = tri[..., :2].min(1), tri[..., :2].max(1)
        self.origin = lo_xy.min(0)
        self.cell = max(float(np.median(hi_xy - lo_xy)) * 2.0, 1e-6)
        i0 = np.floor((lo_xy - self.origin) / self.cell).astype(np.int64)
        i1 = np.floor((hi_xy - self.origin) / self.cell).astype(np.int64)
        self.cols = int(i1[:, 1].max()) + 1
        self.rows = int(i1[:, 0].max()) + 1
        # every (cell, triangle) pair of the triangles' xy bounding boxes, sorted by cell
        span = i1 - i0 + 1
        counts = span[:, 0] * span[:, 1]
        tri_of = np.repeat(np.arange(len(tri)), counts)
        k = np.arange(len(tri_of)) - np.repeat(np.cumsum(counts) - counts, counts)
        row = i0[tri_of, 0] + k // span[tri_of, 1]
        key = row * self.cols + i0[tri_of, 1] + k % span[tri_of, 1]
        order = np.argsort(key, kind="stable")
        self.key, self.tri_of = key[order], tri_of[order]

    def __call__(self, points: np.ndarray, chunk: int = 20_000) -> np.ndarray:
        """Winding numbers (P,) int64 at points (P, 3)."""
        points = np.asarray(points, np.float64).reshape(-1, 3).copy()
        out = np.zeros(len(points), np.int64)
        if self.empty or len(points) == 0:
            return out
        points[:, :2] += np.random.default_rng(0).uniform(-1e-7, 1e-7, (len(points), 2))
        for s in range(0, len(points), chunk):
            out[s : s + chunk] = self._count(points[s : s + chunk])
        return out

    def _count(self, p: np.ndarray) -> np.ndarray:
        cell = np.floor((p[:, :2] - self.origin) / self.cell).astype(np.int64)
        valid = (cell >= 0).all(1) & (cell[:, 0] < self.rows) & (cell[:, 1] < self.cols)
        pkey = np.where(valid, cell[:, 0] * self.cols + cell[:, 1], -1)
        first = np.searchsorted(self.key, pkey, "left")
        n = np.where(valid, np.searchsorted(self.key, pkey, "right") - first, 0)
        pt = np.repeat(np.arange(len(p)), n)
        t = self.tri_of[np.repeat(first, n) + np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)]
        q, ta, tb, tc = p[pt], self.a[t], self.b[t], self.c[t]
        area = self.nz[t]
        safe = np.where(area == 0, 1.0, area)
        # barycentric coordinates of the point's xy in the triangle's xy projection
        w_b = ((q[:, 0] - ta[:, 0]) * (tc[:, 1] - ta[:, 1])
               - (q[:, 1] - ta[:, 1]) * (tc[:, 0] - ta[:, 0])) / safe  # fmt: skip
        w_c = ((tb[:, 0] - ta[:, 0]) * (q[:, 1] - ta[:, 1])
               - (tb[:, 1] - ta[:, 1]) * (q[:, 0] - ta[:, 0])) / safe  # fmt: skip
        w_a = 1 - w_b - w_c
        hit = (area != 0) & (w_a >= 0) & (w_b >= 0) & (w_c >= 0)
        z = w_a * ta[:, 2] + w_b * tb[:, 2] + w_c * tc[:, 2]
        above = hit & (z > q[:, 2])
        return np.bincount(pt[above], np.sign(area[above]), len(p)).round().astype(np.int64)


def embree_winding_numbers(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray,
                           max_hits: int = 10_000, bvh=None,
                           directions: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """Winding numbers (P,) int64 of the closed mesh (V, 3) / (F, 3) at points (P, 3), counted
    as :class:`WindingNumber` counts them (a ray from each point, +z by default; +1 per crossed
    triangle facing along the ray, −1 per one facing against it) but with Embree's BVH ray
    caster (:class:`~xavatar.ops.embree.TriangleBVH`): every ray is cast again just past its
    last hit until it leaves the mesh.  Several times faster for one query (measured in
    benchmarks/bench_animate.py).  ``bvh``: a TriangleBVH already holding these vertices and
    faces (e.g. refitted frame after frame), else one is built.  ``directions`` (P, 3): each
    point's ray direction (the count is the same along any ray of a closed mesh; a point just
    outside the surface along its normal, cast along that normal, mostly leaves at once —
    one query instead of several).  Float32; points are jittered by 1e-6 m so that no ray runs
    exactly through an edge.  Needs embreex.
    """
    from xavatar.ops.embree import TriangleBVH

    points = np.asarray(points, np.float64).reshape(-1, 3)
    out = np.zeros(len(points), np.int64)
    if len(faces) == 0 or len(points) == 0:
        return out
    vertices, faces = np.asarray(vertices, np.float64), np.asarray(faces)
    bvh = TriangleBVH(vertices, faces) if bvh is None else bvh
    origins = points.copy()
    jitter = np.random.default_rng(0).uniform(-1e-6, 1e-6, (len(points), 3))
    if directions is None:  # +z: only the faces' xy orientation matters
        facing = np.sign(_signed_xy_area2(vertices[faces])).astype(np.int64)  # +1: looks +z
        origins[:, :2] += jitter[:, :2]
        rays = np.tile(np.float32([0.0, 0.0, 1.0]), (len(points), 1))
    else:
        tri = vertices[faces]
        face_normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).astype(np.float32)
        origins += jitter
        rays = np.asarray(directions, np.float32).reshape(-1, 3)
    origins = origins.astype(np.float32)
    active = np.arange(len(points))
    for _ in range(max_hits):
        if not len(active):
            break
        t, prim = bvh.intersect(origins[active], rays[active])
        crossed = prim >= 0
        active, prim, t = active[crossed], prim[crossed], t[crossed]
        if directions is None:
            out[active] += facing[prim]
        else:
            along = np.einsum("ij,ij->i", face_normals[prim], rays[active])
            out[active] += np.sign(along).astype(np.int64)
        origins[active] += rays[active] * (t + 1e-6)[:, None]  # just past the crossing
    return out


def winding_numbers(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray,
                    bvh=None, directions: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """Winding numbers (P,) of the closed mesh (V, 3) / (F, 3) at points (P, 3), for one
    query: :func:`embree_winding_numbers` (with ``bvh`` and ``directions`` if given) where
    Embree loads, else :class:`WindingNumber` (the reference; numpy only, +z rays)."""
    from xavatar.ops import embree

    if bvh is None and not embree.available():
        return WindingNumber(vertices, faces)(points)
    return embree_winding_numbers(vertices, faces, points, bvh=bvh, directions=directions)


def remove_interior(vertices: np.ndarray, faces: np.ndarray, offset: float = 1e-3, bvh=None,
                    normals: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Drop the faces of a self-intersecting closed mesh that lie inside another part of it.

    A forward-skinned canonical surface overlaps itself where two canonical regions map to
    the same posed place (e.g. the halves of a skirt skinned to each thigh when the legs
    close).  The posed avatar is the union of those parts — posed occupancy is the maximum over
    all canonical correspondences (SNARF, X-Avatar) — so surface lying inside another part is
    not surface.  A vertex is interior when the point ``offset`` (m) outside it along its
    normal has winding number ≥ 1; a face goes when two of its vertices are interior.
    ``bvh``: a :class:`~xavatar.ops.embree.TriangleBVH` already holding this mesh (the
    tracked avatar refits one per frame); ``normals`` (V, 3): the mesh's
    :func:`vertex_normals`, where the caller has them already.  Returns the kept vertices
    (V', 3), faces (F', 3) re-indexed and the kept vertex indices (V',) into the input.
    """
    vertices = np.asarray(vertices)
    if len(faces) == 0:
        return vertices, faces, np.arange(len(vertices))
    normals = vertex_normals(vertices, faces) if normals is None else normals
    probe = vertices + offset * normals
    # cast along the normals: most probes leave the surface at once (see embree_winding_numbers)
    interior = winding_numbers(vertices, faces, probe, bvh=bvh, directions=normals) >= 1
    keep_face = interior[faces].sum(1) < 2
    if keep_face.all():
        return vertices, faces, np.arange(len(vertices))
    faces = faces[keep_face]
    used = np.flatnonzero(np.bincount(faces.reshape(-1), minlength=len(vertices)))
    remap = np.full(len(vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[faces], used
