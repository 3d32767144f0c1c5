"""Stateless, batched rigid-body and skinning functions shared by every body-model backend.

Shape letters used throughout xavatar: B batch (frames), N points, V mesh vertices,
J bones, F faces, I initialisation candidates.  Transforms are homogeneous 4×4 matrices that
act on column vectors: ``x' = T @ [x, 1]``.

The one linear-blend-skinning kernel of xavatar lives here: :func:`blend_rows` (Σ_j w_j T_j as
one flattened (J, 12) matmul), :func:`skin_points` and, for rows of different frames,
:func:`per_frame` / :func:`blend_rows_per_frame`.  The body layer, the forward deformer and the
voxel skinning field (whose pre-blend fast path interpolates this kernel's output) all use it.
"""

from collections.abc import Callable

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


def blend_rows(weights: Tensor, transforms: Tensor) -> Tensor:
    """Blended rigid parts Σ_j w_j T_j[:3, :] — the skinning kernel, one flattened matmul.

    weights (*S, N, J), or (N, J) shared by every frame; transforms (*S, J, 4, 4), S any batch
    shape (also none) → (*S, N, 3, 4).  Memory is O(N·12) per frame, never O(N·J·16).
    """
    return (weights @ transforms[..., :3, :].flatten(-2)).unflatten(-1, (3, 4))


def skin_points(points: Tensor, blended: Tensor) -> Tensor:
    """Apply blended transforms (..., 3, 4) to points (..., 3) → (..., 3) (shapes broadcast)."""
    return (blended[..., :3] @ points.unsqueeze(-1)).squeeze(-1) + blended[..., 3]


def per_frame(fn: Callable[[int, Tensor], Tensor], rows: Tensor, batch: Tensor) -> Tensor:
    """Evaluate ``fn`` frame by frame on rows that belong to different frames.

    rows (K, ...), batch (K,) frame index of each row; ``fn(b, rows_b (K_b, ...)) → (K_b, ...)``
    is called once per frame present → (K, ...) in the rows' order.  Sorted frame indices (the
    deformer's candidates: contiguous blocks) are split by counts without a copy; any other
    order is stably sorted first and unsorted after, so each frame sees its rows in their
    original order either way (no rows: one call ``fn(0, rows)``).  Differentiable through
    ``fn``.
    """
    frames, counts = torch.unique_consecutive(batch, return_counts=True)
    frames_l, counts_l = torch.stack([frames.to(counts.dtype), counts]).tolist()
    if len(frames_l) <= 1:
        return fn(frames_l[0] if frames_l else 0, rows)
    if all(a < b for a, b in zip(frames_l, frames_l[1:], strict=False)):
        return torch.cat([fn(b, r) for b, r in zip(frames_l, rows.split(counts_l), strict=True)])
    order = torch.argsort(batch, stable=True)
    inverse = torch.empty_like(order)
    inverse[order] = torch.arange(order.numel(), device=order.device)
    return per_frame(fn, rows[order], batch[order])[inverse]


def blend_rows_per_frame(weights: Tensor, transforms: Tensor, batch: Tensor) -> Tensor:
    """:func:`blend_rows` for rows of different frames, grouped by frame so that no
    (K, J, 12) tensor is built: weights (K, J), transforms (B, J, 4, 4), batch (K,) → (K, 3, 4).
    """
    return per_frame(lambda b, w: blend_rows(w, transforms[b]), weights, batch)


def blend_transforms(weights: Tensor, transforms: Tensor) -> Tensor:
    """Per-point blended homogeneous transforms Σ_j w_j T_j, all 16 entries (the reference
    blend; :func:`blend_rows` is its top 3×4).

    weights (*S, N, J) or (N, J), transforms (*S, J, 4, 4) → (*S, N, 4, 4); the callers'
    (B, N, J) or (N, J) with (B, J, 4, 4) gives (B, N, 4, 4).
    """
    return (weights @ transforms.flatten(-2)).unflatten(-1, (4, 4))


def linear_blend_skinning(points: Tensor, weights: Tensor, transforms: Tensor) -> Tensor:
    """Forward linear blend skinning x' = Σ_j w_j T_j x.

    points (*S, N, 3) or (N, 3); weights (*S, N, J) or (N, J); transforms (*S, J, 4, 4)
    → (*S, N, 3).  Memory is O(N·12) per frame, not O(N·J·16).
    """
    return skin_points(points, blend_rows(weights, transforms))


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
