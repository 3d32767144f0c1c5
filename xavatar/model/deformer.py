"""SNARF-style forward deformer: learned skinning, Broyden correspondence search with
part-aware initialisation, and implicit differentiation (seed §2.4, reference §3).

Shapes: B frames, N points, I initial bones, J bones; M = B·N·I flattened candidates.
"""

import torch
from torch import Tensor, nn

from xavatar.body import lbs
from xavatar.model.broyden import broyden


class ForwardDeformer(nn.Module):
    """x_d = Σ_j w_j(x_c) B_j x_c with a learned weight field, and its inverse by root finding.

    Args:
        skinning: a skinning field (``weights(xc (…, 3)) → (…, J)``).
        max_steps, tolerance, divergence: Broyden settings (X-Avatar: 50, 1e-5 m, 1).
        chunk: maximum number of candidates solved at once (bounds memory).
    """

    def __init__(
        self,
        skinning: nn.Module,
        max_steps: int = 50,
        tolerance: float = 1e-5,
        divergence: float = 1.0,
        chunk: int = 200_000,
    ) -> None:
        super().__init__()
        self.skinning = skinning
        self.max_steps, self.tolerance, self.divergence, self.chunk = (
            max_steps, tolerance, divergence, chunk)  # fmt: skip

    def weights(self, xc: Tensor) -> Tensor:
        return self.skinning(xc)

    @staticmethod
    def _blend(weights: Tensor, tfs: Tensor, batch: Tensor) -> Tensor:
        """Per-row blended 3×4 transforms: weights (K, J), tfs (B, J, 4, 4), batch (K,) → (K, 3, 4).

        Rows are grouped by frame so no (K, J, 4, 4) tensor is ever built."""
        return lbs.blend_rows_per_frame(weights, tfs, batch)

    def forward_skinning(self, xc: Tensor, tfs: Tensor) -> Tensor:
        """Canonical points xc (B, N, 3) → deformed (B, N, 3) with the learned weights.
        Without autograd a voxel field interpolates its pre-blended transforms (12 channels
        instead of J weights; the same values, as in the search)."""
        grad = torch.is_grad_enabled() and (xc.requires_grad or tfs.requires_grad
                                            or any(p.requires_grad for p in self.parameters()))
        if not grad and hasattr(self.skinning, "pre_blend"):
            b, n, _ = xc.shape
            rows = torch.arange(b, device=xc.device).repeat_interleave(n)
            blended = self.skinning.blended_at(self.skinning.pre_blend(tfs), xc.reshape(-1, 3),
                                               rows)  # fmt: skip
            return lbs.skin_points(xc.reshape(-1, 3), blended).view(b, n, 3)
        return lbs.skin_points(xc, lbs.blend_rows(self.weights(xc), tfs))

    @torch.no_grad()
    def search(self, xd: Tensor, tfs: Tensor, bones: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Canonical candidates for deformed points, one per init bone (SNARF).

        xd (B, N, 3), tfs (B, J, 4, 4), bones (I,) init bone indices →
        xc (B, N, I, 3), converged (B, N, I) bool, residual (B, N, I).
        Each candidate starts at B_i⁻¹ x_d (rigid inverse of init bone i).
        """
        inv = torch.linalg.inv(tfs[:, bones])  # (B, I, 4, 4)
        x0 = (inv[:, None, :, :3, :3] @ xd[:, :, None, :, None]).squeeze(-1) + inv[
            :, None, :, :3, 3
        ]
        return self.search_from(xd, tfs, x0)

    @staticmethod
    def starts_from_weights(xd: Tensor, tfs: Tensor, weights: Tensor) -> Tensor:
        """Search starts (B, N, 3) from given skinning weights (B, N, J) at deformed points
        xd (B, N, 3): the inverse of the blended transform, (Σ_j w_j B_j)⁻¹ x_d — e.g. with the
        body model's weights of each point's nearest registration vertex, a start that is
        already at the root for points on an unclothed body."""
        blended = lbs.blend_rows(weights, tfs)  # (B, N, 3, 4)
        rot_inv = torch.linalg.inv(blended[..., :3])
        return (rot_inv @ (xd - blended[..., 3]).unsqueeze(-1)).squeeze(-1)

    @torch.no_grad()
    def search_from(self, xd: Tensor, tfs: Tensor, x0: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Broyden from given starts: xd (B, N, 3), tfs (B, J, 4, 4), starts x0 (B, N, I, 3) →
        xc (B, N, I, 3), converged (B, N, I) bool, residual (B, N, I).  A non-finite start
        counts as not converged (residual inf)."""
        b, n, i, _ = x0.shape
        finite = torch.isfinite(x0).all(-1).reshape(-1)
        x0 = torch.where(finite[:, None], x0.reshape(-1, 3), torch.zeros_like(x0.reshape(-1, 3)))
        target = xd[:, :, None, :].expand(b, n, i, 3).reshape(-1, 3)
        batch = torch.arange(b, device=xd.device).repeat_interleave(n * i)
        out_x = torch.empty_like(x0)
        out_ok = torch.empty(x0.shape[0], dtype=torch.bool, device=xd.device)
        out_res = torch.empty(x0.shape[0], device=xd.device)
        pre = self.skinning.pre_blend(tfs) if hasattr(self.skinning, "pre_blend") else None

        def blended(x, rows_batch):
            if pre is not None:  # voxel field: interpolate pre-blended transforms (exact)
                return self.skinning.blended_at(pre, x, rows_batch)
            return self._blend(self.weights(x), tfs, rows_batch)

        for start in range(0, x0.shape[0], self.chunk):
            sl = slice(start, start + self.chunk)
            xs, ts, bs = x0[sl], target[sl], batch[sl]

            def residual(x, rows, ts=ts, bs=bs):
                return lbs.skin_points(x, blended(x, bs[rows])) - ts[rows]

            # initial inverse Jacobian: inverse of the blended rotation (ignores ∂w/∂x, as the
            # official evaluation mode; Broyden's updates correct it)
            m0 = blended(xs, bs)
            j_inv = torch.linalg.inv(m0[:, :, :3])
            res = broyden(residual, xs, j_inv, self.max_steps, self.tolerance, self.divergence)
            out_x[sl], out_ok[sl], out_res[sl] = res.x, res.converged, res.residual
        out_ok &= finite
        out_res = torch.where(finite, out_res, torch.full_like(out_res, float("inf")))
        return out_x.view(b, n, i, 3), out_ok.view(b, n, i), out_res.view(b, n, i)

    def jacobian(self, xc: Tensor, tfs: Tensor, create_graph: bool = True) -> tuple[Tensor, Tensor]:
        """Exact ∂x_d/∂x_c (incl. ∂w/∂x) at xc (B, N, 3) → (x_d (B, N, 3), J (B, N, 3, 3)).

        x_d keeps its graph to the skinning parameters; J is built with create_graph so losses
        on normals reach the skinning field."""
        with torch.enable_grad():
            x = xc if xc.requires_grad else xc.detach().requires_grad_(True)
            xd = self.forward_skinning(x, tfs)
            rows = [
                torch.autograd.grad(
                    xd[..., k].sum(), x, retain_graph=True, create_graph=create_graph
                )[0]
                for k in range(3)
            ]
        return xd, torch.stack(rows, dim=-2)

    def implicit_correction(self, xc_star: Tensor, tfs: Tensor) -> Tensor:
        """Attach gradients to roots: returns x_c with the value of ``xc_star`` (B, N, 3) and
        dx_c/dθ = −J⁻¹ ∂x_d/∂θ (implicit function theorem), θ = skinning params and tfs."""
        x = xc_star.detach().requires_grad_(True)
        xd, jac = self.jacobian(x, tfs, create_graph=False)
        j_inv = torch.linalg.inv(jac.detach())
        return xc_star.detach() - (j_inv @ (xd - xd.detach()).unsqueeze(-1)).squeeze(-1)
