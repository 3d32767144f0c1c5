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
) -> tuple[np.ndarray, np.ndarray, int]:
    """Iso-surface (level 0) of ``field(points (N, 3)) → logits (N,)`` inside the box.

    Returns vertices (V, 3), faces (F, 3) and the number of field evaluations.  ``band``: cells
    whose |logit| at the coarser level is below ``band`` (or change sign) are refined.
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

    res = coarse
    grid = np.stack(np.meshgrid(*(np.arange(res),) * 3, indexing="ij"), -1).reshape(-1, 3)
    values = evaluate(grid.astype(float), res).reshape(res, res, res)
    while res < resolution:
        new_res = min(2 * res - 1, resolution)
        up = F.interpolate(torch.from_numpy(values)[None, None], size=(new_res,) * 3,
                           mode="trilinear", align_corners=True)[0, 0].numpy()  # fmt: skip
        # refine near the surface: a dilated mask of small |value| on the coarse grid
        near = torch.from_numpy((np.abs(values) < band).astype(np.float32))[None, None]
        near = F.max_pool3d(near, 3, stride=1, padding=1)
        mask = F.interpolate(near, size=(new_res,) * 3, mode="nearest")[0, 0].numpy() > 0
        idx = np.argwhere(mask)
        if len(idx):
            up[mask] = evaluate(idx.astype(float), new_res)
        values, res = up, new_res
    if values.max() <= 0 or values.min() >= 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), evaluations
    verts, faces, _, _ = measure.marching_cubes(values, level=0.0)
    verts = lo + verts / (res - 1) * (hi - lo)
    # occupancy grows inward: flip winding so normals point out
    return verts.astype(np.float32), faces[:, ::-1].astype(np.int64).copy(), evaluations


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
