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

import weakref

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from xavatar.body import lbs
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
        ancestors = torch.zeros(j, j)  # ancestors[j, a] = 1 if a ≠ root lies on root → j
        for c in range(1, j):
            a = c
            while a > 0:
                ancestors[c, a] = 1.0
                a = parents[a]
        self.register_buffer("ancestors", ancestors, persistent=False)
        self.register_buffer(
            "parent_index", torch.tensor([max(p, 0) for p in parents]), persistent=False
        )
        self.register_buffer("is_leaf", torch.tensor([not ch for ch in children]), persistent=False)
        self.num_bones = j

    def forward(self, logits: Tensor) -> Tensor:
        """Log-space form: log w_j = Σ_{a on the path to j} term_a + log σ(s_j), with
        term_a = log(1 − σ(s_parent(a))) + log share_a, computed as one matmul with the
        ancestor matrix (``forward_reference`` is the plain level-by-level product)."""
        j = self.num_bones
        stop_logit, branch = logits[..., :j], logits[..., j:]
        log_stop = torch.where(self.is_leaf, torch.zeros_like(stop_logit), -F.softplus(-stop_logit))
        log_go = torch.where(
            self.is_leaf, torch.full_like(stop_logit, -1e4), -F.softplus(stop_logit)
        )
        log_share = self._log_share(branch)
        term = log_go.index_select(-1, self.parent_index) + log_share
        term = torch.cat([torch.zeros_like(term[..., :1]), term[..., 1:]], dim=-1)  # root: log 1
        log_reach = term @ self.ancestors.T.to(term.dtype)
        return torch.exp(log_reach + log_stop)

    def _log_share(self, branch: Tensor) -> Tensor:
        """log softmax of branch logits among siblings (children of the same parent)."""
        parent = self.parent_index
        bmax = branch.detach().amax(-1, keepdim=True)
        e = torch.exp(branch - bmax)
        e = torch.cat(
            [torch.zeros_like(e[..., :1]), e[..., 1:]], dim=-1
        )  # the root has no siblings
        denom = torch.zeros_like(e).index_add_(-1, parent, e)
        return branch - bmax - torch.log(denom.index_select(-1, parent).clamp_min(1e-30))

    def forward_reference(self, logits: Tensor) -> Tensor:
        """Slow, obviously-correct reference: reach probabilities level by level."""
        j = self.num_bones
        stop = torch.sigmoid(logits[..., :j])
        stop = torch.where(self.is_leaf, torch.ones_like(stop), stop)
        share = torch.exp(self._log_share(logits[..., j:]))
        reach = [None] * j
        reach[0] = torch.ones_like(stop[..., 0])
        for c in range(1, j):
            p = self.parents[c]
            reach[c] = reach[p] * (1 - stop[..., p]) * share[..., c]
        return torch.stack(reach, dim=-1) * stop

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


class VoxelGrids(nn.Module):
    """Several axis-aligned voxel grids with trilinear interpolation; later boxes override
    earlier ones where they contain the point (box 0 covers everything, border-clamped).

    boxes: list of (min (3,), max (3,), resolution (D, H, W)) — D along z, H along y, W along x.
    Values are stored per box as (D·H·W, C) rows, so interpolation gathers contiguous rows.
    """

    #: False: every lookup runs the reference eight-corner sum (the benchmarks' reference path)
    fused: bool = True

    def __init__(self, boxes) -> None:
        super().__init__()
        self.res = [tuple(int(r) for r in res) for _, _, res in boxes]
        self._corners = torch.tensor([[dx, dy, dz] for dz in (0, 1) for dy in (0, 1)
                                      for dx in (0, 1)])  # fmt: skip
        self.register_buffer(
            "box_min", torch.stack([torch.as_tensor(b[0], dtype=torch.float32) for b in boxes])
        )
        self.register_buffer(
            "box_max", torch.stack([torch.as_tensor(b[1], dtype=torch.float32) for b in boxes])
        )

    def centers(self, k: int) -> Tensor:
        """Voxel-corner positions of box k, (D·H·W, 3), in row order."""
        d, h, w = self.res[k]
        zs, ys, xs = (torch.linspace(0, 1, n) for n in (d, h, w))
        zz, yy, xx = torch.meshgrid(zs, ys, xs, indexing="ij")
        u = torch.stack([xx, yy, zz], -1).reshape(-1, 3).to(self.box_min.device)
        return self.box_min[k] + u * (self.box_max[k] - self.box_min[k])

    def _interp(self, k: int, values: Tensor, x: Tensor) -> Tensor:
        """Trilinear lookup as an explicit sum over the eight corners (one gather of all of
        them, so that autograd builds one dense gradient of ``values``, not eight)."""
        d, h, w = self.res[k]
        size = torch.tensor([w, h, d], device=x.device, dtype=x.dtype)
        u = (x - self.box_min[k]) / (self.box_max[k] - self.box_min[k]) * (size - 1)
        u = torch.minimum(torch.maximum(u, torch.zeros_like(u)), size - 1)
        i0 = torch.minimum(u.floor(), size - 2).long()
        f = u - i0
        corner = self._corners.to(x.device)  # (8, 3) offsets (dx, dy, dz)
        ic = i0[:, None, :] + corner  # (N, 8, 3)
        idx = (ic[..., 2] * h + ic[..., 1]) * w + ic[..., 0]
        wt = torch.where(corner.bool(), f[:, None, :], 1 - f[:, None, :]).prod(-1)  # (N, 8)
        gathered = values[idx.reshape(-1)].view(x.shape[0], 8, -1)
        return (gathered * wt[..., None]).sum(1)

    def _sample(self, k: int, values: Tensor, x: Tensor) -> Tensor:
        """:meth:`_interp` as one fused ``grid_sample`` kernel (the same trilinear, border-clamped
        values; ~2.5× faster on CPU) — first-order autograd only, so :meth:`interpolate` uses it
        where no gradient is taken."""
        if x.shape[0] == 0:
            return values.new_zeros(0, values.shape[-1])
        d, h, w = self.res[k]
        c = values.shape[-1]
        volume = values.T.reshape(1, c, d, h, w)
        g = (x - self.box_min[k]) / (self.box_max[k] - self.box_min[k]) * 2 - 1
        out = F.grid_sample(volume, g.view(1, 1, 1, -1, 3), mode="bilinear",
                            padding_mode="border", align_corners=True)  # fmt: skip
        return out.view(c, -1).T

    def interpolate(self, values: list[Tensor], x: Tensor, reference: bool = False) -> Tensor:
        """values[k] (V_k, C), points x (N, 3) → (N, C).  Without autograd (no grad mode, or
        neither input needs a gradient) the lookups run as ``grid_sample``; with it, or with
        ``reference``, as the explicit eight-corner sum (differentiable to any order: the
        training losses take gradients of gradients through it)."""
        grad = torch.is_grad_enabled() and (x.requires_grad or any(v.requires_grad for v in values))
        lookup = self._interp if grad or reference or not self.fused else self._sample
        out = lookup(0, values[0], x)
        for k in range(1, len(values)):
            inside = ((x >= self.box_min[k]) & (x <= self.box_max[k])).all(-1)
            if inside.any():
                idx = inside.nonzero().squeeze(-1)
                out = out.index_copy(0, idx, lookup(k, values[k], x[idx]))
        return out


class VoxelSkinningField(nn.Module):
    """Skinning weights on voxel grids (body + finer part boxes), trilinearly interpolated.

    Each voxel stores hierarchical-softmax logits; the field at x is the trilinear blend of the
    voxels' weight vectors (still ≥ 0 and summing to 1).  Because the blend is linear in the
    weights, per-voxel *pre-blended* transforms Σ_j w_j B_j interpolate to exactly Σ_j w_j(x) B_j
    — the Fast-SNARF trick that makes each Broyden step a 12-channel lookup.

    Args:
        parents: kinematic tree.
        boxes: list of (min (3,), max (3,), resolution (D, H, W)); box 0 = the whole body.
    """

    #: Reuse a pre-blend across calls (see :meth:`pre_blend`); off: a blend per call (the
    #: reference path of benchmarks/bench_train.py --throughput).
    reuse_blend = True

    def __init__(self, parents: list[int], boxes) -> None:
        super().__init__()
        self.softmax = HierarchicalSoftmax(parents)
        self.grids = VoxelGrids(boxes)
        channels = 2 * len(parents)
        self.logits = nn.ParameterList(
            [nn.Parameter(torch.zeros(d * h * w, channels)) for d, h, w in self.grids.res]
        )
        self._cache: dict = {}
        # (weakref to tfs, its version, the voxel weights list, the blend): see pre_blend
        self._blend_cache: tuple | None = None

    def voxel_weights(self) -> list[Tensor]:
        """Per-voxel weights (V_k, J) for each box; recomputed only when parameters change."""
        grad = torch.is_grad_enabled()
        key = (tuple(p._version for p in self.logits), self.logits[0].device, self.logits[0].dtype)
        hit = self._cache.get(grad)
        if hit is not None and hit[0] == key:
            return hit[1]
        other = self._cache.get(True)
        if not grad and other is not None and other[0] == key:
            w = [t.detach() for t in other[1]]  # a training step's weights, without the graph
        else:
            w = [self.softmax(p * SOFT_BLEND) for p in self.logits]
        self._cache[grad] = (key, w)
        return w

    def total_variation(self) -> Tensor:
        """Smoothness of the field: squared weight difference (summed over bones) between
        neighbouring voxels, averaged per axis and summed over axes and boxes.  Free voxels
        that drift apart make forward skinning stretch canonical faces into spikes; Fast-SNARF
        regularises its voxel logits with a total-variation term for the same reason."""
        total = self.logits[0].new_zeros(())
        for w, (d, h, wd) in zip(self.voxel_weights(), self.grids.res, strict=True):
            grid = w.view(d, h, wd, -1)
            for axis in range(3):
                total = total + grid.diff(dim=axis).pow(2).sum(-1).mean()
        return total

    def clear_cache(self) -> None:
        """Forget cached voxel weights (call once per training step, before the forward)."""
        self._cache = {}
        self._blend_cache = None

    def forward(self, xc: Tensor) -> Tensor:
        shape = xc.shape[:-1]
        out = self.grids.interpolate(self.voxel_weights(), xc.reshape(-1, 3))
        return out.reshape(*shape, -1)

    def pre_blend(self, tfs: Tensor) -> list[Tensor]:
        """Per-voxel blended 3×4 transforms for frames tfs (B, J, 4, 4) → [(B, V_k, 12)].

        The voxel fast path: ``blended_at`` interpolates these 12 channels instead of J weights,
        which equals ``lbs.blend_rows(self(x), tfs)`` (up to rounding) because interpolation is
        linear.  Without autograd the result is kept for the next call with the same ``tfs``
        tensor (same object, unmodified) and the same voxel weights: a training step's searches
        (registration starts, then each init group's fallback) share one blend."""
        weights = self.voxel_weights()
        if torch.is_grad_enabled() or not self.reuse_blend:
            return [lbs.blend_rows(w, tfs).flatten(-2) for w in weights]
        hit = self._blend_cache
        if hit is not None and hit[0]() is tfs and hit[1] == tfs._version and hit[2] is weights:
            return hit[3]
        blended = [lbs.blend_rows(w, tfs).flatten(-2) for w in weights]
        self._blend_cache = (weakref.ref(tfs), tfs._version, weights, blended)
        return blended

    def blended_at(self, pre: list[Tensor], x: Tensor, batch: Tensor) -> Tensor:
        """Σ_j w_j(x) B_j (K, 3, 4) for rows x (K, 3) of frames ``batch`` (K,)."""

        def at(b: int, xb: Tensor) -> Tensor:
            return self.grids.interpolate([p[b] for p in pre], xb)

        return lbs.per_frame(at, x, batch).view(-1, 3, 4)

    @torch.no_grad()
    def fit_to(self, weight_fn) -> None:
        """Set every voxel to the logits of ``weight_fn(points (N, 3)) → weights (N, J)``."""
        for k in range(len(self.logits)):
            self.set_weights(k, weight_fn(self.grids.centers(k)))

    @torch.no_grad()
    def set_weights(self, k: int, weights: Tensor) -> None:
        """Set box k's voxels to the logits of ``weights`` (V_k, J) (rows sum to 1)."""
        self.logits[k].copy_(self.softmax.inverse(weights) / SOFT_BLEND)
        self.clear_cache()
