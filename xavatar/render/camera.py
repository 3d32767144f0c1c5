"""Pinhole cameras in the OpenCV convention (x right, y down, z into the scene).

``extrinsic`` maps world → camera: ``x_cam = R x_world + t`` (4×4), as stored in X-Humans
``render/cameras.npz``; ``intrinsic`` is the 3×3 K.  Depth images hold z in camera coordinates
(metres), not the distance along the ray.
"""

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class Camera:
    """One pinhole camera.  intrinsic (3, 3); extrinsic (4, 4) world → camera; image W × H."""

    intrinsic: np.ndarray
    extrinsic: np.ndarray
    width: int
    height: int

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates (3,)."""
        r, t = self.extrinsic[:3, :3], self.extrinsic[:3, 3]
        return -r.T @ t

    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """World-space ray origins and unit directions for every pixel centre, (H·W, 3) each,
        in row-major order (row = y)."""
        ys, xs = np.mgrid[0 : self.height, 0 : self.width]
        pix = np.stack([xs + 0.5, ys + 0.5, np.ones_like(xs, dtype=float)], -1).reshape(-1, 3)
        dirs_cam = pix @ np.linalg.inv(self.intrinsic).T  # z = 1
        r = self.extrinsic[:3, :3]
        dirs = dirs_cam @ r  # camera → world: Rᵀ d
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        return np.broadcast_to(self.center, dirs.shape).copy(), dirs

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) → pixel coordinates (N, 2) and camera-space depth z (N,)."""
        cam = points @ self.extrinsic[:3, :3].T + self.extrinsic[:3, 3]
        uvw = cam @ self.intrinsic.T
        return uvw[:, :2] / uvw[:, 2:3], cam[:, 2]


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """World → camera extrinsic (4, 4), OpenCV axes, camera at ``eye`` looking at ``target``."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))  # right = forward × up, with y pointing down
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    r = np.stack([x, y, z])  # rows: camera axes in world coordinates
    ext = np.eye(4)
    ext[:3, :3] = r
    ext[:3, 3] = -r @ eye
    return ext


def orbit_cameras(
    center: np.ndarray,
    radius: float = 6.0,
    height: float = 0.0,
    count: int = 100,
    width: int = 800,
    height_px: int = 1200,
    fov_deg: float = 30.0,
) -> tuple[np.ndarray, np.ndarray]:
    """``count`` cameras on a horizontal circle around ``center``, raised by ``height``, all
    looking at ``center`` — the layout of the official X-Humans RGB-D renders (radius 6 m,
    800 × 1200 px, vertical field of view 30°: f = 600 / tan 15° ≈ 2239 px).

    Returns intrinsic (3, 3) and extrinsics (count, 4, 4).
    """
    f = (height_px / 2) / math.tan(math.radians(fov_deg) / 2)
    k = np.array([[f, 0, width / 2], [0, f, height_px / 2], [0, 0, 1.0]])
    center = np.asarray(center, float)
    ext = []
    for i in range(count):
        a = 2 * math.pi * i / count
        eye = center + np.array([radius * math.sin(a), height, radius * math.cos(a)])
        ext.append(look_at(eye, center))
    return k, np.stack(ext)
