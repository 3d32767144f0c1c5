"""Depth image + camera → coloured point cloud with normals oriented toward the camera (the
RGB-D preprocessing of X-Avatar: Open3D back-projection, then normals from the local
neighbourhood — a KD-tree search of radius 0.1 m and at most 30 neighbours)."""

import numpy as np
from scipy.spatial import cKDTree

from xavatar.render.camera import Camera

#: Depth values outside (0, MAX_DEPTH] metres are background (the official code uses > 10).
MAX_DEPTH = 10.0
#: Neighbours closer in depth than this (metres) belong to the same surface; larger jumps are
#: occlusion boundaries, whose pixels are dropped.
DEPTH_JUMP = 0.05
#: Points per batch of :func:`estimate_normals` (bounds the (B, k, 3) neighbour array).
_CHUNK = 65536


def valid_depth(depth: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels holding a depth (finite, in (0, MAX_DEPTH] metres)."""
    return np.isfinite(depth) & (depth > 0) & (depth <= MAX_DEPTH)


def pixels_to_world(camera: Camera, xs: np.ndarray, ys: np.ndarray, z: np.ndarray) -> np.ndarray:
    """World points (N, 3) of pixel columns xs (N,), rows ys (N,) (integer pixel indices; the
    ray goes through the pixel centre) at camera-space depths z (N,) metres."""
    pix = np.stack([xs + 0.5, ys + 0.5, np.ones(len(xs))], -1)
    cam = (pix @ np.linalg.inv(camera.intrinsic).T) * np.asarray(z, np.float64)[:, None]
    r, t = camera.extrinsic[:3, :3], camera.extrinsic[:3, 3]
    return (cam - t) @ r  # camera → world: Rᵀ (x − t)


def estimate_normals(
    points: np.ndarray, viewpoint: np.ndarray, k: int = 30, radius: float = 0.1
) -> np.ndarray:
    """Unit normals (N, 3) of points (N, 3): the smallest principal axis of each point's ``k``
    nearest neighbours within ``radius`` (the point itself included), flipped to face
    ``viewpoint`` (3,) — Open3D's ``estimate_normals(KDTreeSearchParamHybrid(radius, k))`` +
    ``orient_normals_towards_camera_location``, which the official preprocessing used.

    A point with fewer than 3 neighbours in ``radius`` has no plane to fit; its normal is the
    unit direction toward ``viewpoint``.
    """
    points = np.asarray(points, np.float64)
    viewpoint = np.asarray(viewpoint, np.float64)
    n = len(points)
    to_view = viewpoint - points
    to_view /= np.maximum(np.linalg.norm(to_view, axis=1, keepdims=True), 1e-12)
    if n < 3:
        return to_view
    k = min(k, n)
    tree = cKDTree(points)
    normals = np.empty_like(points)
    padded = np.vstack([points, np.zeros((1, 3))])  # index n = "no neighbour" from cKDTree
    for start in range(0, n, _CHUNK):
        q = points[start : start + _CHUNK]
        dist, idx = tree.query(q, k=k, distance_upper_bound=radius)
        found = np.isfinite(dist)  # (B, k)
        count = found.sum(1)
        w = found[..., None].astype(np.float64)
        nb = padded[idx] * w  # (B, k, 3), missing neighbours zeroed
        mean = nb.sum(1) / np.maximum(count, 1)[:, None]
        d = (nb - mean[:, None]) * w
        cov = d.transpose(0, 2, 1) @ d  # (B, 3, 3); matmul is ~15× faster than einsum here
        _, vecs = np.linalg.eigh(cov)  # eigenvalues ascending: column 0 = plane normal
        nrm = vecs[:, :, 0]
        facing = to_view[start : start + _CHUNK]
        nrm = np.where((np.einsum("ij,ij->i", nrm, facing) < 0)[:, None], -nrm, nrm)
        normals[start : start + _CHUNK] = np.where((count >= 3)[:, None], nrm, facing)
    return normals


def backproject(
    depth: np.ndarray, camera: Camera, color: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """depth (H, W) camera-z metres, optional color (H, W, 3) uint8 →
    points (N, 3) world, colors (N, 3) uint8, normals (N, 3) world unit vectors facing the camera.

    Pixels whose four neighbours are not all foreground (silhouette edges) are dropped, as are
    pixels with a depth jump larger than :data:`DEPTH_JUMP` across them (occlusion boundaries:
    real sensors put "flying pixels" there).  Normals come from :func:`estimate_normals` on the
    kept points, as real RGB-D input has no mesh to take them from.
    """
    valid = valid_depth(depth)
    z = np.where(valid, depth, 0).astype(np.float64)
    keep = np.zeros_like(valid)
    keep[1:-1, 1:-1] = (
        valid[1:-1, 1:-1] & valid[1:-1, 2:] & valid[1:-1, :-2] & valid[2:, 1:-1] & valid[:-2, 1:-1]
    )
    keep[1:-1, 1:-1] &= (np.abs(z[1:-1, 2:] - z[1:-1, :-2]) <= DEPTH_JUMP) & (
        np.abs(z[2:, 1:-1] - z[:-2, 1:-1]) <= DEPTH_JUMP
    )
    ys, xs = np.nonzero(keep)
    points = pixels_to_world(camera, xs, ys, z[ys, xs])
    normals = estimate_normals(points, camera.center)
    if color is None:
        colors = np.full((len(points), 3), 255, np.uint8)
    else:
        colors = color[ys, xs].astype(np.uint8)
    return points, colors, normals


def free_space_points(
    depth: np.ndarray,
    camera: Camera,
    count: int,
    rng: np.random.Generator,
    front: tuple[float, float] = (0.02, 0.3),
    margin_px: int = 4,
    depth_pad: float = 0.2,
) -> np.ndarray:
    """World points (≤ count, 3) that a depth image shows to be empty space (free-space
    carving).  Half lie on the rays of observed pixels, between ``front`` metres (camera z) in
    front of the observed surface; half on the rays of background pixels at least
    ``margin_px`` pixels from any observed one (so depth holes on the body are not mistaken for
    background) inside the foreground's bounding box, at depths within the foreground's range
    ± ``depth_pad``.  Empty if the image has no valid depth."""
    from scipy.ndimage import binary_dilation

    valid = valid_depth(depth)
    if not valid.any() or count <= 0:
        return np.zeros((0, 3))
    ys, xs = np.nonzero(valid)
    pick = rng.integers(0, len(ys), count // 2)
    z_front = depth[ys[pick], xs[pick]] - rng.uniform(*front, len(pick))
    pixels = [(xs[pick], ys[pick], z_front)]
    near = binary_dilation(valid, iterations=margin_px)
    y0, y1, x0, x1 = ys.min(), ys.max(), xs.min(), xs.max()
    pad_y, pad_x = (y1 - y0) // 10 + margin_px, (x1 - x0) // 10 + margin_px
    box = np.zeros_like(valid)
    box[max(0, y0 - pad_y) : y1 + pad_y + 1, max(0, x0 - pad_x) : x1 + pad_x + 1] = True
    bys, bxs = np.nonzero(box & ~near)
    if len(bys):
        lo, hi = depth[valid].min() - depth_pad, depth[valid].max() + depth_pad
        pick = rng.integers(0, len(bys), count - count // 2)
        pixels.append((bxs[pick], bys[pick], rng.uniform(max(lo, 1e-3), hi, len(pick))))
    px, py, z = (np.concatenate([p[j] for p in pixels]) for j in range(3))
    keep = z > 1e-3
    return pixels_to_world(camera, px[keep], py[keep], z[keep])
