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
    refine_steps: int = 10,
) -> Triangulation:
    """Robust confidence-weighted triangulation of each landmark.

    Every pair of views proposes a point (DLT).  Each proposal is scored over *all* views by a
    truncated quadratic (MSAC): Σ_v c_v min(e_v, τ)² with e_v its reprojection error and
    τ = ``max_error_px``; the cheapest wins.  It is then refined by iteratively reweighted
    DLT over the views within τ, each weighted c_v / (1 + (2 e_v / τ)²) (Cauchy), so that every
    fair view counts and a swapped or misplaced detection (far beyond τ) does not.  τ must
    exceed the detector's scatter: under a tighter one only a few views agree, often two
    nearly opposite ones whose rays meet at a grazing angle (measured with MediaPipe on
    synthetic scans at 960 px and τ = 8 px: elbows 9–15 cm off).

    points (V, L, 2) pixels (NaN = not detected), confidence (V, L) in [0, 1], projections
    (V, 3, 4).
    """
    v, n = confidence.shape
    weights = np.where(np.isfinite(points).all(-1), confidence, 0.0)
    tau2 = float(max_error_px) ** 2
    pairs = [(a, b) for a in range(v) for b in range(a + 1, v)]
    best_cost = np.full(n, np.inf)
    world = np.full((n, 3), np.nan)
    for a, b in pairs:
        w = np.zeros_like(weights)
        w[[a, b]] = weights[[a, b]] > 0
        both = (w[a] > 0) & (w[b] > 0)
        if not both.any():
            continue
        proposal = dlt(points, w, projections)
        err = reprojection_errors(proposal, points, projections)  # (V, L)
        sq = np.where(weights > 0, np.minimum(np.nan_to_num(err, nan=np.inf) ** 2, tau2), 0.0)
        cost = np.where(both & np.isfinite(proposal).all(1), (weights * sq).sum(0), np.inf)
        better = cost < best_cost
        best_cost[better] = cost[better]
        world[better] = proposal[better]
    final_w = np.zeros_like(weights)
    for _ in range(max(1, refine_steps)):
        found = np.isfinite(world).all(1)
        err = reprojection_errors(np.where(found[:, None], world, 0.0), points, projections)
        err = np.where(found[None], np.nan_to_num(err, nan=np.inf), np.inf)
        final_w = np.where(err <= max_error_px, weights / (1.0 + 4.0 * err**2 / tau2), 0.0)
        refined = dlt(points, final_w, projections)
        keep = np.isfinite(refined).all(1)
        world[keep] = refined[keep]
    used = final_w > 0
    ok = used.sum(0) >= min_views
    err = reprojection_errors(np.nan_to_num(world), points, projections)
    with np.errstate(invalid="ignore"):
        mean_err = np.where(ok, np.where(used, err, 0).sum(0) / np.maximum(used.sum(0), 1), np.nan)
        conf = np.where(ok, np.where(used, weights, 0).sum(0) / np.maximum(used.sum(0), 1), 0.0)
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
