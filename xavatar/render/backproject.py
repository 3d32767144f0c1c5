"""Depth image + camera → coloured point cloud with normals oriented toward the camera (the
RGB-D preprocessing of X-Avatar, done on the pixel grid instead of a KD-tree)."""

import numpy as np

from xavatar.render.camera import Camera

#: Depth values outside (0, MAX_DEPTH] metres are background (the official code uses > 10).
MAX_DEPTH = 10.0


def backproject(
    depth: np.ndarray, camera: Camera, color: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """depth (H, W) camera-z metres, optional color (H, W, 3) uint8 →
    points (N, 3) world, colors (N, 3) uint8, normals (N, 3) world unit vectors facing the camera.

    Normals are the cross product of central differences on the pixel grid; pixels whose four
    neighbours are not all foreground (silhouette edges) are dropped, as are depth jumps larger
    than 5 cm between neighbours.
    """
    h, w = depth.shape
    valid = np.isfinite(depth) & (depth > 0) & (depth <= MAX_DEPTH)
    ys, xs = np.mgrid[0:h, 0:w]
    kinv = np.linalg.inv(camera.intrinsic)
    pix = np.stack([xs + 0.5, ys + 0.5, np.ones_like(xs, dtype=float)], -1)
    cam = (pix @ kinv.T) * np.where(valid, depth, 0)[..., None]  # (H, W, 3) camera frame
    dx = np.zeros_like(cam)
    dy = np.zeros_like(cam)
    dx[:, 1:-1] = cam[:, 2:] - cam[:, :-2]
    dy[1:-1] = cam[2:] - cam[:-2]
    inner = np.zeros_like(valid)
    inner[1:-1, 1:-1] = (
        valid[1:-1, 1:-1] & valid[1:-1, 2:] & valid[1:-1, :-2] & valid[2:, 1:-1] & valid[:-2, 1:-1]
    )
    jump = (np.abs(dx[..., 2]) > 0.05) | (np.abs(dy[..., 2]) > 0.05)
    keep = inner & ~jump
    n = np.cross(dx[keep], dy[keep])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    ok = norm[:, 0] > 1e-12
    n = n[ok] / norm[ok]
    p = cam[keep][ok]
    n = np.where((np.einsum("ij,ij->i", n, p) > 0)[:, None], -n, n)  # face the camera (origin)
    r, t = camera.extrinsic[:3, :3], camera.extrinsic[:3, 3]
    points = (p - t) @ r  # camera → world: Rᵀ (x − t)
    normals = n @ r
    if color is None:
        colors = np.full((len(points), 3), 255, np.uint8)
    else:
        colors = color[keep][ok].astype(np.uint8)
    return points, colors, normals
