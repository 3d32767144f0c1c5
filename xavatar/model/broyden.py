"""Batched Broyden root finding (SNARF / DEQ style) with convergence and divergence masking."""

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class BroydenResult:
    """x (M, 3) best iterate, residual norm (M,), converged (M,) bool, steps used."""

    x: Tensor
    residual: Tensor
    converged: Tensor
    steps: int


@torch.no_grad()
def broyden(
    fn: Callable[[Tensor, Tensor], Tensor],
    x0: Tensor,
    jacobian_inv0: Tensor,
    max_steps: int = 50,
    tolerance: float = 1e-5,
    divergence: float = 1.0,
) -> BroydenResult:
    """Solve fn(x) = 0 for M independent 3-vectors.

    ``fn(x, active)`` returns residuals (K, 3) for the rows ``active`` (K,) of x (K, 3), so that
    converged and diverged rows cost nothing.  ``jacobian_inv0`` (M, 3, 3) is the initial
    inverse Jacobian.  Rows stop when their residual norm is < ``tolerance`` (converged) or
    > ``divergence`` (diverged); each keeps its best iterate.  Uses "good Broyden" rank-1 updates
    of the inverse Jacobian.
    """
    m = x0.shape[0]
    x = x0.clone()
    all_rows = torch.arange(m, device=x0.device)
    g = fn(x, all_rows)
    norm = g.norm(dim=-1)
    best_x, best_norm = x.clone(), norm.clone()
    j_inv = jacobian_inv0.clone()
    active = (norm >= tolerance) & (norm <= divergence)
    steps = 0
    for steps in range(1, max_steps + 1):  # noqa: B007
        idx = active.nonzero().squeeze(-1)
        if idx.numel() == 0:
            break
        ji, gi = j_inv[idx], g[idx]
        dx = -(ji @ gi.unsqueeze(-1)).squeeze(-1)
        x_new = x[idx] + dx
        g_new = fn(x_new, idx)
        dg = g_new - gi
        # good Broyden: J⁻¹ += (dx − J⁻¹ dg) dxᵀ J⁻¹ / (dxᵀ J⁻¹ dg)
        ji_dg = (ji @ dg.unsqueeze(-1)).squeeze(-1)
        denom = (dx * ji_dg).sum(-1, keepdim=True)
        denom = torch.where(denom.abs() < 1e-12, torch.full_like(denom, 1e-12), denom)
        update = ((dx - ji_dg) / denom).unsqueeze(-1) @ (dx.unsqueeze(-2) @ ji)
        j_inv[idx] = ji + update
        x[idx], g[idx] = x_new, g_new
        n = g_new.norm(dim=-1)
        better = n < best_norm[idx]
        best_x[idx[better]] = x_new[better]
        best_norm[idx[better]] = n[better]
        active[idx] = (n >= tolerance) & (n <= divergence) & torch.isfinite(n)
    return BroydenResult(best_x, best_norm, best_norm < tolerance, steps)
