"""Landmarks on a body model: each landmark is a fixed convex combination of a few of the
body's vertices and joints, so it follows pose, shape and expression like a joint regressor.

A landmark set is defined once, on the canonical body, from canonical 3D positions (a
detector's triangulated points on renders of the body, or named joints and vertices):
:func:`fit_regressor` finds, for each point, non-negative weights over its nearest vertices and
joints that sum to one and reproduce it.
"""

from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import nnls
from scipy.spatial import cKDTree
from torch import Tensor

from xavatar.errors import XAvatarError


@dataclass
class LandmarkRegressor:
    """names (L,); index (L, K) into cat(vertices, joints) (V + J); weight (L, K), rows sum
    to 1.  ``residual`` (L,) metres: how far the combination is from the point it was fitted
    to."""

    names: list[str]
    index: Tensor
    weight: Tensor
    residual: np.ndarray

    def __call__(self, vertices: Tensor, joints: Tensor) -> Tensor:
        """vertices (B, V, 3), joints (B, J, 3) → landmarks (B, L, 3)."""
        points = torch.cat([vertices, joints], dim=1)
        return (points[:, self.index] * self.weight.to(points).unsqueeze(-1)).sum(2)

    def to_dict(self) -> dict[str, np.ndarray]:
        return {"names": np.asarray(self.names), "index": self.index.numpy(),
                "weight": self.weight.numpy(), "residual": self.residual}  # fmt: skip

    @staticmethod
    def of_joints(names: list[str], joints: list[int], num_vertices: int) -> "LandmarkRegressor":
        """Landmarks that are body joints themselves: ``joints`` (L,) indices into the body's
        (J,) joints, ``num_vertices`` V of the body (joints follow the vertices in the pool)."""
        index = torch.as_tensor(joints, dtype=torch.long).reshape(-1, 1) + num_vertices
        return LandmarkRegressor(list(names), index, torch.ones(len(index), 1),
                                 np.zeros(len(index)))  # fmt: skip

    @staticmethod
    def from_dict(data: dict) -> "LandmarkRegressor":
        return LandmarkRegressor([str(n) for n in data["names"]],
                                 torch.as_tensor(np.asarray(data["index"]), dtype=torch.long),
                                 torch.as_tensor(np.asarray(data["weight"]), dtype=torch.float32),
                                 np.asarray(data["residual"], np.float64))  # fmt: skip


def fit_regressor(
    names: list[str],
    points: np.ndarray,
    vertices: np.ndarray,
    joints: np.ndarray,
    candidates: int = 24,
) -> LandmarkRegressor:
    """Express each point (L, 3) as a convex combination of its ``candidates`` nearest body
    points among vertices (V, 3) and joints (J, 3), all of the same canonical body.

    Non-negative least squares with the sum-to-one row weighted heavily; a point outside the
    hull of its candidates gets the closest combination (its distance is ``residual``)."""
    points = np.asarray(points, np.float64)
    if points.shape != (len(names), 3) or not np.isfinite(points).all():
        raise XAvatarError(f"landmark points must be ({len(names)}, 3) and finite")
    pool = np.concatenate([vertices, joints]).astype(np.float64)
    _, nearest = cKDTree(pool).query(points, k=candidates)
    index = np.zeros((len(points), candidates), np.int64)
    weight = np.zeros((len(points), candidates))
    residual = np.zeros(len(points))
    for i, (p, idx) in enumerate(zip(points, nearest, strict=True)):
        a = np.concatenate([pool[idx].T, 10.0 * np.ones((1, candidates))])  # (4, K)
        w, _ = nnls(a, np.concatenate([p, [10.0]]))
        w = w / w.sum()
        index[i], weight[i] = idx, w
        residual[i] = np.linalg.norm(w @ pool[idx] - p)
    return LandmarkRegressor(list(names), torch.from_numpy(index),
                             torch.from_numpy(weight).float(), residual)  # fmt: skip
