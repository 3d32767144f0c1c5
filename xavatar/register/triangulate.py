"""Multi-view triangulation of 2D landmarks: confidence-weighted DLT with outlier-view rejection,
and a visibility check of 3D points against rendered depth.

Shapes: V views, L landmarks.  ``projections`` are the 3×4 matrices K [R | t] of OpenCV cameras
(:class:`xavatar.render.camera.Camera`), pixels with x right and y down.
"""

from dataclasses import dataclass

import numpy as np

from xavatar.render.camera import Camera


@dataclass
class Triangulation:
    """points (L, 3) world, NaN where fewer than ``min_views`` views remain; confidence (L,):
    mean 2D confidence of the views used (0 = not triangulated); error_px (L,): mean
    reprojection error over the views used; used (V, L) bool."""

    points: np.ndarray
    confidence: np.ndarray
    error_px: np.ndarray
    used: np.ndarray


def projection_matrix(camera: Camera) -> np.ndarray:
    """(3, 4) K [R | t] of a camera."""
    return camera.intrinsic @ camera.extrinsic[:3]


def dlt(points: np.ndarray, weights: np.ndarray, projections: np.ndarray) -> np.ndarray:
    """Weighted linear triangulation of each landmark.

    points (V, L, 2), weights (V, L) ≥ 0 (0 = view not used), projections (V, 3, 4)
    → (L, 3); landmarks with fewer than two weighted views are NaN.  Each view contributes the
    rows x·P₃ − P₁ and y·P₃ − P₂ scaled by its weight; the point is the right singular vector of
    the smallest singular value.
    """
    pts = np.nan_to_num(points)
    rows_x = pts[..., 0:1] * projections[:, None, 2] - projections[:, None, 0]  # (V, L, 4)
    rows_y = pts[..., 1:2] * projections[:, None, 2] - projections[:, None, 1]
    a = np.concatenate([rows_x, rows_y], axis=0)  # (2V, L, 4)
    # unit rows, so pixel magnitudes do not act as weights; then the view's confidence
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    a = (a * np.concatenate([weights, weights], 0)[..., None]).transpose(1, 0, 2)  # (L, 2V, 4)
    _, _, vt = np.linalg.svd(a)
    h = vt[:, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = h[:, :3] / h[:, 3:4]
    enough = (weights > 0).sum(0) >= 2
    out[~enough] = np.nan
    return out


def reprojection_errors(world: np.ndarray, points: np.ndarray, projections: np.ndarray):
    """Pixel distance (V, L) between the projections of world (L, 3) and points (V, L, 2)."""
    homo = np.concatenate([world, np.ones((len(world), 1))], 1)
    uvw = np.einsum("vij,lj->vli", projections, homo)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[..., :2] / uvw[..., 2:3]
    return np.linalg.norm(uv - points, axis=-1)


def triangulate(
    points: np.ndarray,
    confidence: np.ndarray,
    projections: np.ndarray,
    max_error_px: float = 8.0,
    min_views: int = 2,
) -> Triangulation:
    """Robust confidence-weighted triangulation of each landmark.

    Every pair of views proposes a point (DLT); the proposal consistent with the most views
    (reprojection error ≤ ``max_error_px``, counted with their confidences; ties: the smaller
    mean error) wins, and the final point is the weighted DLT of its consistent views.  A
    swapped or misplaced detection in some views is thus outvoted even when it is not the
    single worst view.

    points (V, L, 2) pixels (NaN = not detected), confidence (V, L) in [0, 1], projections
    (V, 3, 4).
    """
    v, n = confidence.shape
    weights = np.where(np.isfinite(points).all(-1), confidence, 0.0)
    pairs = [(a, b) for a in range(v) for b in range(a + 1, v)]
    best_score = np.full(n, -1.0)
    best_err = np.full(n, np.inf)
    best_inliers = np.zeros((v, n), bool)
    for a, b in pairs:
        w = np.zeros_like(weights)
        w[[a, b]] = weights[[a, b]] > 0
        both = (w[a] > 0) & (w[b] > 0)
        if not both.any():
            continue
        world = dlt(points, w, projections)
        err = reprojection_errors(world, points, projections)  # (V, L)
        inl = (weights > 0) & (err <= max_error_px) & both[None]
        score = (weights * inl).sum(0)
        mean_err = np.where(inl, err, 0).sum(0) / np.maximum(inl.sum(0), 1)
        tie = (np.abs(score - best_score) <= 1e-9) & (mean_err < best_err)
        better = both & ((score > best_score + 1e-9) | tie)
        best_score[better], best_err[better] = score[better], mean_err[better]
        best_inliers[:, better] = inl[:, better]
    final_w = np.where(best_inliers, weights, 0.0)
    world = dlt(points, final_w, projections)
    used = final_w > 0
    ok = used.sum(0) >= min_views
    err = reprojection_errors(world, points, projections)
    with np.errstate(invalid="ignore"):
        mean_err = np.where(ok, np.where(used, err, 0).sum(0) / np.maximum(used.sum(0), 1), np.nan)
        conf = np.where(ok, final_w.sum(0) / np.maximum(used.sum(0), 1), 0.0)
    world[~ok] = np.nan
    used[:, ~ok] = False
    return Triangulation(world, conf, mean_err, used)


def visible_in(world: np.ndarray, cameras: list[Camera], depths: list[np.ndarray],
               tolerance: float = 0.1) -> np.ndarray:  # fmt: skip
    """(V, L) bool: world point l (L, 3) is in view v's image and not hidden behind the surface
    rendered in ``depths[v]`` (camera z, 0 = background) by more than ``tolerance`` metres.
    Landmarks sit up to a few centimetres inside the body (joints), hence the tolerance."""
    out = np.zeros((len(cameras), len(world)), bool)
    finite = np.isfinite(world).all(1)
    for i, (cam, depth) in enumerate(zip(cameras, depths, strict=True)):
        uv, z = cam.project(np.where(finite[:, None], world, 0))
        x, y = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        inside = finite & (z > 0) & (x >= 0) & (y >= 0) & (x < cam.width) & (y < cam.height)
        surface = np.zeros(len(world))
        surface[inside] = depth[y[inside], x[inside]]
        out[i] = inside & ((surface <= 0) | (z <= surface + tolerance))
    return out
