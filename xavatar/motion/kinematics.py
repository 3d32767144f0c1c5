"""Rotation and kinematic-tree helpers shared by the motion readers, the retargeting and export.

Conventions (the SMPL-X / BVH convention, also :class:`xavatar.body.BodyParams`'): a skeleton
has rest joint positions ``rest`` (J, 3) and per-frame *local* rotations R_j (T, J, 3, 3)
expressed in the axes of the rest pose's world frame.  Forward kinematics composes them down
the tree: G_j = G_parent · R_j, p_j = p_parent + G_parent (rest_j − rest_parent), and the
root joint sits at ``root`` (T, 3).  A BVH joint's Euler channels are exactly such local
rotations (its rest frames are the world axes).
"""

import numpy as np
from torch import Tensor

from xavatar.body.lbs import axis_angle_to_matrix, matrix_to_axis_angle
from xavatar.body.pose import (  # noqa: F401  (re-exported: motion code imports them from here)
    _levels,
    body_rotations,
    forward_kinematics,
    params_from_rotations,
    rest_joints,
)

_AXES = {"X": 0, "Y": 1, "Z": 2}


def axis_rotation(axis: str, degrees: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) by ``degrees`` (...) about the world axis ``axis`` ("X"/"Y"/"Z")."""
    a = np.radians(np.asarray(degrees, np.float64))
    c, s = np.cos(a), np.sin(a)
    out = np.zeros((*a.shape, 3, 3))
    i = _AXES[axis]
    j, k = (i + 1) % 3, (i + 2) % 3
    out[..., i, i] = 1.0
    out[..., j, j], out[..., j, k] = c, -s
    out[..., k, j], out[..., k, k] = s, c
    return out


def euler_to_matrix(order: str, degrees: np.ndarray) -> np.ndarray:
    """Intrinsic Euler angles → rotations: ``order`` "ZXY" with degrees (..., 3) gives
    R = Rz(d0) · Rx(d1) · Ry(d2), the BVH reading of channels listed in that order."""
    r = np.broadcast_to(np.eye(3), (*degrees.shape[:-1], 3, 3)).copy()
    for n, axis in enumerate(order):
        r = r @ axis_rotation(axis, degrees[..., n])
    return r


def matrix_to_euler(order: str, rotation: np.ndarray) -> np.ndarray:
    """Inverse of :func:`euler_to_matrix` for three distinct axes → degrees (..., 3)."""
    from scipy.spatial.transform import Rotation

    flat = rotation.reshape(-1, 3, 3)
    angles = Rotation.from_matrix(flat).as_euler(order.upper(), degrees=True)
    return angles.reshape(*rotation.shape[:-2], 3)


def forward_kinematics_reference(
    rotations: np.ndarray, rest: np.ndarray, parents: list[int], root: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The same as :func:`forward_kinematics`, one frame and one joint at a time (the slow,
    obviously correct reference of tests and benchmarks)."""
    t, j = rotations.shape[:2]
    glob = np.zeros((t, j, 3, 3))
    pos = np.zeros((t, j, 3))
    for f in range(t):
        for k, p in enumerate(parents):
            if p < 0:
                glob[f, k] = rotations[f, k]
                pos[f, k] = root[f]
            else:
                glob[f, k] = glob[f, p] @ rotations[f, k]
                pos[f, k] = pos[f, p] + glob[f, p] @ (rest[k] - rest[p])
    return glob, pos


# ---- quaternions and resampling --------------------------------------------------------------


def matrix_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """(..., 3, 3) → unit quaternions (..., 4) as (x, y, z, w)."""
    from scipy.spatial.transform import Rotation

    flat = rotation.reshape(-1, 3, 3)
    return Rotation.from_matrix(flat).as_quat().reshape(*rotation.shape[:-2], 4)


def quaternion_to_matrix(quat: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    flat = quat.reshape(-1, 4)
    return Rotation.from_quat(flat).as_matrix().reshape(*quat.shape[:-1], 3, 3)


def resample_times(n_frames: int, fps_in: float, fps_out: float) -> np.ndarray:
    """Source-frame positions (fractional) of the output frames k / fps_out that lie within
    the source's duration (n_frames − 1) / fps_in."""
    duration = (n_frames - 1) / fps_in
    count = int(np.floor(duration * fps_out + 1e-3)) + 1
    return np.arange(count) / fps_out * fps_in


def resample_rotations(rotations: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Slerp local rotations (T, J, 3, 3) at fractional frame positions ``at`` (K,)."""
    q = matrix_to_quaternion(rotations)  # (T, J, 4)
    for f in range(1, len(q)):  # keep consecutive frames in one hemisphere
        flip = (q[f] * q[f - 1]).sum(-1) < 0
        q[f, flip] *= -1
    i0 = np.clip(np.floor(at).astype(int), 0, len(q) - 1)
    i1 = np.clip(i0 + 1, 0, len(q) - 1)
    w = (at - i0)[:, None, None]
    a, b = q[i0], q[i1]
    dot = np.clip((a * b).sum(-1, keepdims=True), -1.0, 1.0)
    theta = np.arccos(dot)
    small = theta < 1e-6
    sin = np.where(small, 1.0, np.sin(theta))
    wa = np.where(small, 1 - w, np.sin((1 - w) * theta) / sin)
    wb = np.where(small, w, np.sin(w * theta) / sin)
    out = wa * a + wb * b
    out /= np.linalg.norm(out, axis=-1, keepdims=True)
    return quaternion_to_matrix(out)


def resample_linear(values: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Linear interpolation of (T, ...) values at fractional frame positions ``at`` (K,)."""
    i0 = np.clip(np.floor(at).astype(int), 0, len(values) - 1)
    i1 = np.clip(i0 + 1, 0, len(values) - 1)
    w = (at - i0).reshape(-1, *([1] * (values.ndim - 1)))
    return (1 - w) * values[i0] + w * values[i1]


# ---- body models as kinematic trees -----------------------------------------------------------


def to_axis_angle(rotations: Tensor) -> Tensor:
    return matrix_to_axis_angle(rotations)


def to_matrix(axis_angle: Tensor) -> Tensor:
    return axis_angle_to_matrix(axis_angle)
