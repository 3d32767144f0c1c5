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
from xavatar.model.skinning import VoxelGrids

#: Logit per metre of signed distance (1 cm outside → logit −3).
PRIOR_SLOPE = 300.0
#: Distances are stored up to this far from the body (m); farther points read as this far.
TRUNCATION = 0.25


class BodySDFPrior(nn.Module):
    def __init__(self, vertices: np.ndarray, faces: np.ndarray, boxes, samples: int = 400_000,
                 support: float | None = None):  # fmt: skip
        super().__init__()
        self.support = support
        self.grids = VoxelGrids(boxes)
        spec = np.ascontiguousarray(vertices, np.float32).tobytes()
        spec += repr([tuple(b[2]) for b in boxes]).encode() + f"trunc{TRUNCATION}".encode()
        key = hashlib.sha1(spec).hexdigest()[:16]
        cache = cache_dir() / "prior" / f"{key}.pt"
        if cache.exists():
            try:
                stored = torch.load(cache, weights_only=True)
                self.sdf = nn.ParameterList([nn.Parameter(v, requires_grad=False) for v in stored])
                return
            except Exception:
                pass  # rebuild a corrupt cache entry
        mesh = trimesh.Trimesh(vertices, faces, process=False)
        surface = np.concatenate([mesh.sample(samples, seed=0), vertices])
        tree = cKDTree(surface)
        values = []
        for k in range(len(boxes)):
            pts = self.grids.centers(k).cpu().numpy()
            dist, _ = tree.query(pts, distance_upper_bound=TRUNCATION)
            dist = np.minimum(dist, TRUNCATION)  # truncated: far points are simply "outside"
            inside = mesh.ray.contains_points(pts)
            values.append(
                torch.from_numpy(np.where(inside, -dist, dist).astype(np.float32))[:, None]
            )
        self.sdf = nn.ParameterList([nn.Parameter(v, requires_grad=False) for v in values])
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_suffix(f".{os.getpid()}.tmp")
        torch.save(values, tmp)
        tmp.replace(cache)

    def distance(self, xc: Tensor) -> Tensor:
        """Signed distance (m, truncated) to the canonical body at xc (…, 3) → (…).

        The grids cover the body's box plus a margin; outside it the distance is the value at
        the nearest box point plus the distance to the box (capped at TRUNCATION) — an upper
        bound that keeps growing away from the body, so that ``support`` holds everywhere (a
        border-clamped lookup would read the margin's few centimetres at any distance)."""
        shape = xc.shape[:-1]
        flat = xc.reshape(-1, 3)
        d = self.grids.interpolate(list(self.sdf), flat)[:, 0]
        lo, hi = self.grids.box_min[0], self.grids.box_max[0]
        gap = (flat - torch.minimum(torch.maximum(flat, lo), hi)).square().sum(-1)
        # clamp before the root: a zero gap (inside the box) then has a zero, not NaN, gradient
        beyond = (d + gap.clamp_min(1e-12).sqrt()).clamp_max(TRUNCATION)
        return torch.where(gap > 0, beyond, d).reshape(shape)

    def forward(self, logit: Tensor, xc: Tensor) -> Tensor:
        """Residual logits (…) at xc (…, 3) → prior + residual, and with ``self.support`` (m)
        capped to empty beyond that distance from the body: canonical space far from the body is
        never occupied (no "ghost" geometry that no training correspondence ever reaches)."""
        d = self.distance(xc)
        out = logit - PRIOR_SLOPE * d
        if self.support is not None:
            out = torch.minimum(out, PRIOR_SLOPE * (self.support - d))
        return out
