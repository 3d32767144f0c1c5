"""Body-shape prior for the geometry field (our speed design for the ``quick`` preset).

The canonical occupancy logit becomes  f(x) = f_mlp(x, θ_b, ψ) − k · sdf_body(x): the MLP learns
a residual (clothes, hair, pose-dependent folds) on top of the subject-shaped body in the star
pose, whose signed distance is precomputed on voxel grids (a coarse body grid plus fine grids
over both hands and the head).  Training then starts from a correct naked body — fingers
included — instead of spending thousands of steps rediscovering it, which a CPU cannot afford.
The ``paper`` preset keeps X-Avatar's plain MLP with geometric initialisation.
"""

import hashlib
import os

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree
from torch import Tensor, nn

from xavatar.io import cache_dir
from xavatar.model.meshing import WindingNumber
from xavatar.model.skinning import VoxelGrids

#: Logit per metre of signed distance (1 cm outside → logit −3).
PRIOR_SLOPE = 300.0
#: Distances are stored up to this far from the body (m); farther points read as this far.
TRUNCATION = 0.25


#: Distances are exact (to a dense surface sample) up to this far from the surface (m); beyond
#: it they come from a sparse sample of SPARSE_SAMPLES points (error: a few mm).
NEAR_BAND = 0.03
SPARSE_SAMPLES = 40_000

#: Beyond this distance (m) from the face the expression shift of the prior fades to zero.
EXPRESSION_REACH = 0.05


def expression_shifts(vertices: np.ndarray, faces: np.ndarray, basis: np.ndarray,
                      points: np.ndarray) -> np.ndarray:  # fmt: skip
    """Per point (P, 3) and expression (E) the outward normal displacement of its nearest
    canonical vertex per unit expression — basis (E, V, 3) of canonical-space vertex
    displacements — faded linearly to 0 at EXPRESSION_REACH from it → (P, E)."""
    normals = trimesh.Trimesh(vertices, faces, process=False).vertex_normals
    dist, idx = cKDTree(vertices).query(points)
    shift = np.einsum("evc,vc->ve", basis[:, idx], normals[idx])
    return (shift * np.clip(1 - dist / EXPRESSION_REACH, 0, 1)[:, None]).astype(np.float32)


#: Width (m) over which a part's residual gain blends into the rest's (the wrist, the jaw line).
GAIN_BLEND = 0.02


def part_gains(vertices: np.ndarray, vertex_gain: np.ndarray, points: np.ndarray,
               blend: float = GAIN_BLEND) -> np.ndarray:  # fmt: skip
    """Residual gain at points (P, 3) from per-vertex gains (V,) of the canonical surface
    (V, 3) → (P,): per gain value g ≠ 1, the share t of that part — 1 where the nearest
    vertex of the part is ``blend``/2 nearer than the nearest other vertex, 0 where it is as
    much farther, linear between — and gain 1 + Σ (g − 1) t."""
    out = np.ones(len(points), np.float64)
    for g in np.unique(vertex_gain):
        if g == 1.0:
            continue
        part = vertex_gain == g
        d_in = cKDTree(vertices[part]).query(points, workers=-1)[0]
        d_out = cKDTree(vertices[~part]).query(points, workers=-1)[0]
        out += (g - 1.0) * np.clip(0.5 + (d_out - d_in) / blend, 0.0, 1.0)
    return out.astype(np.float32)


class BodySDFPrior(nn.Module):
    """The canonical body's signed distance on voxel grids, optionally moved by the frame's
    expression: with ``expression_basis`` (E, V, 3) (the body model's canonical vertex
    displacement per unit expression) the distance near the face becomes
    sdf₀(x) − Σ_k ψ_k a_k(x), a_k the outward normal displacement of the nearest vertex
    (first order in ψ; tangential motion is left to the residual).  The avatar then starts
    with the body model's own expressions instead of having to learn each from ψ — the
    advantage SMPLX+D has by construction.  The shifts live on ``expression_box`` (the
    head's box) only; outside it they are zero."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, boxes, samples: int = 400_000,
                 support: float | None = None, expression_basis: np.ndarray | None = None,
                 expression_box=None, surfaces: list | None = None,
                 union_body: bool = False, gain_vertices: np.ndarray | None = None,
                 vertex_gain: np.ndarray | None = None):  # fmt: skip
        """``vertices`` (V, 3), ``faces`` (F, 3): the surface whose signed distance the grids
        hold (and whose normals the expression shifts follow).  ``surfaces``: instead, several
        closed meshes [(vertices, faces)] (the ``scans`` prior's carried scans) whose signed
        distances are combined by their per-voxel median — a majority vote on inside, robust
        to a frame whose carried scan put geometry where the others do not.  ``union_body``:
        the median is joined with the ``vertices`` surface (min of the distances: the naked
        body is inside the clothes) — the ``depth`` prior, whose fused surface leaves the
        hands to the body (:func:`xavatar.train.displacements.fused_depth_surface`).
        ``vertex_gain`` (V,) on ``gain_vertices`` (V, 3) (the naked canonical body): the
        residual's gain per part (:func:`part_gains`, stored on the same grids); None: 1."""
        super().__init__()
        self.support = support
        self.gain: int | None = None  # number of gain grids (buffers gain_0 …)
        self.expressions = None
        if expression_basis is not None:
            self.expressions = VoxelGrids([expression_box])
            pts = self.expressions.centers(0).cpu().numpy()
            shifts = expression_shifts(vertices, faces, expression_basis, pts)
            self.shifts = nn.Parameter(torch.from_numpy(shifts), requires_grad=False)
        self.grids = VoxelGrids(boxes)
        if vertex_gain is not None and np.any(vertex_gain != 1.0):
            # recomputed from the body (under a second), not stored: a checkpoint's state
            # holds the distances only, and the gain follows the config
            self.gain = len(self.grids.res)
            for k in range(self.gain):
                pts = self.grids.centers(k).cpu().numpy()
                g = torch.from_numpy(part_gains(gain_vertices, vertex_gain, pts))[:, None]
                self.register_buffer(f"gain_{k}", g, persistent=False)
        if surfaces is None:  # the key of a single surface is that of its vertices alone
            spec = np.ascontiguousarray(vertices, np.float32).tobytes()
        else:
            spec = b"median" + b"".join(np.ascontiguousarray(v, np.float32).tobytes()
                                        + np.ascontiguousarray(f, np.int64).tobytes()
                                        for v, f in surfaces)  # fmt: skip
        if union_body:
            spec += b"union" + np.ascontiguousarray(vertices, np.float32).tobytes()
        spec += repr([tuple(b[2]) for b in boxes]).encode() + f"trunc{TRUNCATION}".encode()
        spec += f"near{NEAR_BAND}/{SPARSE_SAMPLES}".encode()
        key = hashlib.sha1(spec).hexdigest()[:16]
        cache = cache_dir() / "prior" / f"{key}.pt"
        if cache.exists():
            try:
                stored = torch.load(cache, weights_only=True)
                self.sdf = nn.ParameterList([nn.Parameter(v, requires_grad=False) for v in stored])
                return
            except Exception:
                pass  # rebuild a corrupt cache entry
        per_surface = [self._signed_distances(v, f, samples)
                       for v, f in (surfaces or [(vertices, faces)])]  # fmt: skip
        combined = [np.median(np.stack(d), 0) for d in zip(*per_surface, strict=True)]
        if union_body:
            combined = [np.minimum(c, b) for c, b in
                        zip(combined, self._signed_distances(vertices, faces, samples),
                            strict=True)]  # fmt: skip
        values = [torch.from_numpy(c.astype(np.float32))[:, None] for c in combined]
        self.sdf = nn.ParameterList([nn.Parameter(v, requires_grad=False) for v in values])
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_suffix(f".{os.getpid()}.tmp")
        torch.save(values, tmp)
        tmp.replace(cache)

    def _signed_distances(self, vertices: np.ndarray, faces: np.ndarray,
                          samples: int) -> list[np.ndarray]:  # fmt: skip
        """Truncated signed distance to one closed mesh at every grid's voxel centres."""
        mesh = trimesh.Trimesh(vertices, faces, process=False)
        dense = np.concatenate([mesh.sample(samples, seed=0), vertices])
        tree = cKDTree(dense)
        # far from the surface a sparse sample is accurate enough (its spacing, a few mm, is
        # small against the distance) and a dense tree's bounded search is what costs: exact
        # within NEAR_BAND, sparse beyond (measured: 14 → 3.2 s on a clothed scan's grids)
        sparse = cKDTree(dense[:: max(len(dense) // SPARSE_SAMPLES, 1)])
        # winding numbers, not ray parity: a displaced (clothed) body may overlap itself
        winding = WindingNumber(vertices, faces)
        out = []
        for k in range(len(self.grids.res)):
            pts = self.grids.centers(k).cpu().numpy()
            dist, _ = tree.query(pts, distance_upper_bound=NEAR_BAND, workers=-1)
            far = ~np.isfinite(dist)
            dist[far] = sparse.query(pts[far], distance_upper_bound=TRUNCATION, workers=-1)[0]
            dist = np.minimum(dist, TRUNCATION)  # truncated: far points are simply "outside"
            out.append(np.where(winding(pts) >= 1, -dist, dist))
        return out

    def distance(self, xc: Tensor, with_gain: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """Signed distance (m, truncated) to the canonical body at xc (…, 3) → (…); with
        ``with_gain`` (a prior with per-part gains) also the residual gain there (…), read in
        the same grid lookup as a second channel (a lookup of its own doubled the prior's cost).

        The grids cover the body's box plus a margin; outside it the distance is the value at
        the nearest box point plus the distance to the box (capped at TRUNCATION) — an upper
        bound that keeps growing away from the body, so that ``support`` holds everywhere (a
        border-clamped lookup would read the margin's few centimetres at any distance)."""
        shape = xc.shape[:-1]
        flat = xc.reshape(-1, 3)
        tables = list(self.sdf)
        if with_gain:
            tables = [torch.cat([t, getattr(self, f"gain_{k}")], 1) for k, t in enumerate(tables)]
        values = self.grids.interpolate(tables, flat)
        d = values[:, 0]
        lo, hi = self.grids.box_min[0], self.grids.box_max[0]
        gap = (flat - torch.minimum(torch.maximum(flat, lo), hi)).square().sum(-1)
        # clamp before the root: a zero gap (inside the box) then has a zero, not NaN, gradient
        beyond = (d + gap.clamp_min(1e-12).sqrt()).clamp_max(TRUNCATION)
        d = torch.where(gap > 0, beyond, d).reshape(shape)
        return (d, values[:, 1].reshape(shape)) if with_gain else d

    def expression_shift(self, xc: Tensor, expression: Tensor) -> Tensor:
        """Outward surface shift (m) at xc (B, …, 3) for expressions (B, E) → (B, …)."""
        flat = xc.reshape(xc.shape[0], -1, 3)
        box = self.expressions
        inside = ((flat >= box.box_min[0]) & (flat <= box.box_max[0])).all(-1)  # (B, P)
        if torch.is_grad_enabled():  # one differentiable expression over every point
            a = box.interpolate([self.shifts], flat.reshape(-1, 3)) * inside.reshape(-1, 1)
            a = a.view(xc.shape[0], -1, a.shape[-1])
            return (a * expression[:, None, :]).sum(-1).view(xc.shape[:-1])
        # without autograd only the points in the head's box are looked up (the rest are 0)
        out = flat.new_zeros(flat.shape[:2])
        b, p = inside.nonzero(as_tuple=True)
        if len(b):
            a = box.interpolate([self.shifts], flat[b, p])  # (K, E)
            out[b, p] = (a * expression[b]).sum(-1)
        return out.view(xc.shape[:-1])

    def forward(self, logit: Tensor, xc: Tensor, expression: Tensor | None = None) -> Tensor:
        """Residual logits (B, …) at xc (B, …, 3) → prior + residual, and with ``self.support``
        (m) capped to empty beyond that distance from the body: canonical space far from the
        body is never occupied (no "ghost" geometry that no training correspondence ever
        reaches).  ``expression`` (B, E): the frames' expressions (with an expression basis)."""
        if self.gain is not None:
            d, gain = self.distance(xc, with_gain=True)
            logit = logit * gain
        else:
            d = self.distance(xc)
        if self.expressions is not None and expression is not None:
            d = d - self.expression_shift(xc, expression)
        out = logit - PRIOR_SLOPE * d
        if self.support is not None:
            out = torch.minimum(out, PRIOR_SLOPE * (self.support - d))
        return out
