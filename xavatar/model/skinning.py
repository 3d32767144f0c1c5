"""Skinning-weight fields over all bones, with a hierarchical softmax over the kinematic tree.

Hierarchical softmax (any tree): each bone j has a "stop" logit s_j and a "branch" logit b_j.
A point's probability of reaching bone j is the product down the path from the root of
(1 − σ(s_parent)) · softmax_{siblings}(b)_j; its weight on j is reach_j · σ(s_j) (leaves stop
with probability 1).  Weights are ≥ 0 and sum to 1 by construction, and neighbouring bones in the
tree compete locally, as in X-Avatar (which does this for SMPL-X's 55 joints with 59 logits; we
use 2J logits so the same code serves Anny's 105 bones).

Two fields with one interface ``weights(xc) → (…, J)``:

* :class:`MLPSkinningField` — the faithful SNARF/X-Avatar network (``paper`` preset).
* :class:`VoxelSkinningField` — logits stored on voxel grids and trilinearly interpolated, in the
  spirit of Fast-SNARF: a coarse grid over the whole body plus finer grids over the hands and the
  head (finger-level detail at a fraction of the cost); ``quick`` preset.
"""

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from xavatar.model.networks import ImplicitMLP

#: Logit temperature of X-Avatar's skinning network (``soft_blend``).
SOFT_BLEND = 20.0


class HierarchicalSoftmax(nn.Module):
    """(…, 2J) logits → (…, J) weights for the tree ``parents`` (parents before children)."""

    def __init__(self, parents: list[int]) -> None:
        super().__init__()
        self.parents = list(parents)
        j = len(parents)
        children = [[c for c in range(j) if parents[c] == p] for p in range(j)]
        depth = [0] * j
        for c in range(1, j):
            depth[c] = depth[parents[c]] + 1
        self.levels = [
            torch.tensor([c for c in range(j) if depth[c] == d]) for d in range(1, max(depth) + 1)
        ]
        self.level_parents = [torch.tensor([parents[c] for c in lv.tolist()]) for lv in self.levels]
        self.register_buffer(
            "parent_index", torch.tensor([max(p, 0) for p in parents]), persistent=False
        )
        self.register_buffer("is_leaf", torch.tensor([not ch for ch in children]), persistent=False)
        self.num_bones = j

    def forward(self, logits: Tensor) -> Tensor:
        j = self.num_bones
        stop_logit, branch = logits[..., :j], logits[..., j:]
        stop = torch.sigmoid(stop_logit)
        stop = torch.where(self.is_leaf, torch.ones_like(stop), stop)
        # softmax of branch logits among siblings (children of the same parent)
        parent = self.parent_index
        bmax = branch.detach().amax(-1, keepdim=True)
        e = torch.exp(branch - bmax)
        e = torch.cat(
            [torch.zeros_like(e[..., :1]), e[..., 1:]], dim=-1
        )  # the root has no siblings
        denom = torch.zeros_like(e).index_add_(-1, parent, e)
        share = e / denom.index_select(-1, parent).clamp_min(1e-30)
        reach = torch.zeros_like(stop)
        reach[..., 0] = 1.0
        for level, level_parents in zip(self.levels, self.level_parents, strict=True):
            level, level_parents = level.to(reach.device), level_parents.to(reach.device)
            value = (reach.index_select(-1, level_parents)
                     * (1 - stop.index_select(-1, level_parents))
                     * share.index_select(-1, level))  # fmt: skip
            reach = reach.index_copy(-1, level, value)
        return reach * stop

    def inverse(self, weights: Tensor, eps: float = 1e-6) -> Tensor:
        """Logits (…, 2J) whose hierarchical softmax reproduces ``weights`` (…, J) (≥ 0, Σ = 1)
        up to ``eps`` clamping — used to initialise voxel grids from template weights."""
        w = weights.clamp_min(0)
        w = w / w.sum(-1, keepdim=True)
        subtree = w.clone()
        for level in reversed(self.levels):  # subtree mass, leaves up
            for c in level.tolist():
                subtree[..., self.parents[c]] = subtree[..., self.parents[c]] + subtree[..., c]
        stop = (w / subtree.clamp_min(eps)).clamp(eps, 1 - eps)
        stop_logit = torch.log(stop) - torch.log1p(-stop)
        branch = torch.log(subtree.clamp_min(eps))
        return torch.cat([stop_logit, branch], dim=-1)


class MLPSkinningField(nn.Module):
    """SNARF/X-Avatar skinning network: x_c (…, 3) → weights (…, J); no PE, no conditioning."""

    def __init__(self, parents: list[int], width: int = 128, depth: int = 5) -> None:
        super().__init__()
        self.softmax = HierarchicalSoftmax(parents)
        self.net = ImplicitMLP(3, 2 * len(parents), width, depth)

    def logits(self, xc: Tensor) -> Tensor:
        return self.net(xc) * SOFT_BLEND

    def forward(self, xc: Tensor) -> Tensor:
        return self.softmax(self.logits(xc))


class VoxelSkinningField(nn.Module):
    """Skinning logits on voxel grids (body + finer part boxes), trilinearly interpolated.

    Args:
        parents: kinematic tree.
        boxes: list of (min (3,), max (3,), resolution (D, H, W)) in canonical space; later boxes
            override earlier ones where they contain the point (first box = the whole body).
    """

    def __init__(
        self, parents: list[int], boxes: list[tuple[Tensor, Tensor, tuple[int, int, int]]]
    ):
        super().__init__()
        self.softmax = HierarchicalSoftmax(parents)
        channels = 2 * len(parents)
        self.grids = nn.ParameterList()
        lo, hi = [], []
        for bmin, bmax, res in boxes:
            self.grids.append(nn.Parameter(torch.zeros(1, channels, *res)))
            lo.append(torch.as_tensor(bmin, dtype=torch.float32))
            hi.append(torch.as_tensor(bmax, dtype=torch.float32))
        self.register_buffer("box_min", torch.stack(lo))
        self.register_buffer("box_max", torch.stack(hi))

    def _sample(self, k: int, xc: Tensor) -> Tensor:
        """Trilinear logits of grid k at points (N, 3) → (N, C); outside points use the border."""
        u = (xc - self.box_min[k]) / (self.box_max[k] - self.box_min[k]) * 2 - 1  # [-1, 1]
        grid = u[None, :, None, None, :]  # (1, N, 1, 1, 3) as (x→W, y→H, z→D)
        out = F.grid_sample(
            self.grids[k], grid, mode="bilinear", padding_mode="border", align_corners=True
        )
        return out[0, :, :, 0, 0].T

    def logits(self, xc: Tensor) -> Tensor:
        shape = xc.shape[:-1]
        flat = xc.reshape(-1, 3)
        out = self._sample(0, flat)
        for k in range(1, len(self.grids)):
            inside = ((flat >= self.box_min[k]) & (flat <= self.box_max[k])).all(-1)
            if inside.any():
                out = out.clone()
                out[inside] = self._sample(k, flat[inside])
        return (out * SOFT_BLEND).reshape(*shape, -1)

    def forward(self, xc: Tensor) -> Tensor:
        return self.softmax(self.logits(xc))

    @torch.no_grad()
    def fit_to(self, weight_fn) -> None:
        """Set every voxel to the logits of ``weight_fn(points (N, 3)) → weights (N, J)``."""
        for k, grid in enumerate(self.grids):
            d, h, w = grid.shape[2:]
            zs, ys, xs = (torch.linspace(0, 1, n) for n in (d, h, w))
            zz, yy, xx = torch.meshgrid(zs, ys, xs, indexing="ij")
            u = torch.stack([xx, yy, zz], -1).reshape(-1, 3)
            pts = self.box_min[k] + u * (self.box_max[k] - self.box_min[k])
            logits = self.softmax.inverse(weight_fn(pts)) / SOFT_BLEND
            grid.copy_(logits.T.reshape(1, -1, d, h, w))
