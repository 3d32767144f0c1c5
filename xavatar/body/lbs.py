"""Stateless, batched rigid-body and skinning functions shared by every body-model backend.

Shape letters used throughout xavatar: B batch (frames), N points, V mesh vertices,
J bones, F faces, I initialisation candidates.  Transforms are homogeneous 4×4 matrices that
act on column vectors: ``x' = T @ [x, 1]``.
"""

import roma
import torch
from torch import Tensor


def axis_angle_to_matrix(axis_angle: Tensor) -> Tensor:
    """Rotation vectors (..., 3) → rotation matrices (..., 3, 3); smooth at zero."""
    return roma.rotvec_to_rotmat(axis_angle)


def matrix_to_axis_angle(rotation: Tensor) -> Tensor:
    """Rotation matrices (..., 3, 3) → rotation vectors (..., 3) with angle in [0, π]."""
    return roma.rotmat_to_rotvec(rotation)


def make_transform(rotation: Tensor, translation: Tensor) -> Tensor:
    """Rotation (..., 3, 3) and translation (..., 3) → homogeneous transform (..., 4, 4)."""
    top = torch.cat([rotation, translation.unsqueeze(-1)], dim=-1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def rotation_about(rotation: Tensor, center: Tensor) -> Tensor:
    """Transform (..., 4, 4) that rotates by ``rotation`` (..., 3, 3) about ``center`` (..., 3)."""
    translation = center - (rotation @ center.unsqueeze(-1)).squeeze(-1)
    return make_transform(rotation, translation)


def invert_rigid(transform: Tensor) -> Tensor:
    """Exact inverse of rigid transforms (..., 4, 4) (rotation + translation, no scale)."""
    rot_t = transform[..., :3, :3].transpose(-1, -2)
    trans = -(rot_t @ transform[..., :3, 3:]).squeeze(-1)
    return make_transform(rot_t, trans)


def apply_transform(transform: Tensor, points: Tensor) -> Tensor:
    """Apply transforms (..., 4, 4) to points (..., N, 3) → (..., N, 3)."""
    return points @ transform[..., :3, :3].transpose(-1, -2) + transform[..., None, :3, 3]


def blend_transforms(weights: Tensor, transforms: Tensor) -> Tensor:
    """Per-point blended transforms Σ_j w_j T_j.

    weights (B, N, J) or (N, J), transforms (B, J, 4, 4) → (B, N, 4, 4).
    """
    if weights.ndim == 2:
        weights = weights.unsqueeze(0)
    return torch.einsum("bnj,bjxy->bnxy", weights, transforms)


def linear_blend_skinning(points: Tensor, weights: Tensor, transforms: Tensor) -> Tensor:
    """Forward linear blend skinning x' = Σ_j w_j T_j x.

    points (B, N, 3) or (N, 3); weights (B, N, J) or (N, J); transforms (B, J, 4, 4)
    → (B, N, 3).  Memory is O(B·N·12), not O(B·N·J·16).
    """
    if points.ndim == 2:
        points = points.unsqueeze(0).expand(transforms.shape[0], -1, -1)
    if weights.ndim == 2:
        weights = weights.unsqueeze(0).expand(transforms.shape[0], -1, -1)
    flat = transforms[..., :3, :].flatten(-2)  # (B, J, 12)
    blended = torch.bmm(weights, flat).unflatten(-1, (3, 4))  # (B, N, 3, 4)
    return (blended[..., :3] @ points.unsqueeze(-1)).squeeze(-1) + blended[..., 3]


def forward_kinematics(local: Tensor, parents: list[int]) -> Tensor:
    """Compose local transforms (B, J, 4, 4) down the tree → world transforms (B, J, 4, 4).

    ``parents[j]`` is the parent index of bone j (-1 for the root); parents come before children.
    """
    world: list[Tensor] = []
    for j, p in enumerate(parents):
        world.append(local[:, j] if p < 0 else world[p] @ local[:, j])
    return torch.stack(world, dim=1)


def conjugate(transform: Tensor, change: Tensor) -> Tensor:
    """Express transforms (..., 4, 4) in another frame: C T C⁻¹ for a rotation ``change`` (3, 3)."""
    c = make_transform(change, change.new_zeros(3))
    return c @ transform @ invert_rigid(c)
