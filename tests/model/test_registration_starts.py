"""Correspondence search from the registration (TrainConfig.registration_starts): one start per
point from its nearest registration vertex, the part-aware init set only where it fails."""

import pytest
import torch
from scipy.spatial import cKDTree

from xavatar.methods import get_method
from xavatar.model.avatar import XAvatar


@pytest.fixture(scope="module")
def posed_points(anny_body):
    """Quick avatar, a posed body, points around its vertices (±1.5 cm), their part labels,
    and their nearest posed vertices."""
    torch.manual_seed(0)
    avatar = XAvatar(get_method("xavatar").config("quick").model, anny_body)
    gen = torch.Generator().manual_seed(3)
    params = anny_body.zero_params(2)
    params.body_pose.copy_(torch.randn(params.body_pose.shape, generator=gen) * 0.3)
    params.left_hand_pose.copy_(torch.randn(params.left_hand_pose.shape, generator=gen) * 0.3)
    with torch.no_grad():
        posed = anny_body(params)
        cond = anny_body.condition(params)
    idx = torch.arange(0, anny_body.num_vertices, 23)
    xd = posed.vertices[:, idx] + torch.randn(2, len(idx), 3, generator=gen) * 0.015
    labels = anny_body.part_labels[idx]
    anchors = torch.stack([torch.from_numpy(cKDTree(posed.vertices[b].numpy()).query(
        xd[b].numpy())[1]) for b in range(2)])  # fmt: skip
    return avatar, xd, cond, posed.bone_transforms, labels, anchors


def test_registration_starts_find_the_part_aware_roots(anny_body, posed_points):
    avatar, xd, cond, tfs, labels, anchors = posed_points
    starts = avatar.deformer.starts_from_weights(
        xd, tfs, anny_body.skinning_weights.detach()[anchors]
    )
    with torch.no_grad():
        part = avatar.query(xd, cond, tfs, labels)
        fast = avatar.query(xd, cond, tfs, labels, starts=starts)
        alone, conv, _ = avatar.deformer.search_from(xd, tfs, starts[:, :, None])
    # almost every point converges from its one start, and the same root as the pooled search
    assert conv.float().mean() > 0.97, conv.float().mean()
    assert fast["converged"].float().mean() >= part["converged"].float().mean() - 0.005
    both = fast["converged"] & part["converged"]
    same = (fast["xc"] - part["xc"]).norm(dim=-1) < 1e-4
    assert same[both].float().mean() > 0.95, same[both].float().mean()
    agree = (fast["logits"] > 0) == (part["logits"] > 0)
    assert agree[both].float().mean() > 0.97
    # where the start converged, query kept it; elsewhere it searched the part's init bones
    kept = conv[..., 0] & conv[..., 0].all(0, keepdim=True)
    assert torch.equal(fast["xc"][kept], alone[..., 0, :][kept])


def test_missing_starts_fall_back_to_the_part_aware_search(posed_points):
    """Non-finite starts (points without an anchor) give exactly the part-aware result."""
    avatar, xd, cond, tfs, labels, _ = posed_points
    none = torch.full_like(xd, float("nan"))
    with torch.no_grad():
        part = avatar.query(xd, cond, tfs, labels)
        fallback = avatar.query(xd, cond, tfs, labels, starts=none)
    for key in ("logits", "xc", "converged"):
        assert torch.equal(part[key], fallback[key]), key


def test_differentiable_query_with_starts_reaches_the_skinning_field(anny_body, posed_points):
    avatar, xd, cond, tfs, labels, anchors = posed_points
    starts = avatar.deformer.starts_from_weights(
        xd, tfs, anny_body.skinning_weights.detach()[anchors]
    )
    avatar.zero_grad()
    out = avatar.query(xd, cond, tfs, labels, differentiable=True, starts=starts)
    out["logits"][out["converged"]].sum().backward()
    grads = [p.grad for p in avatar.deformer.skinning.parameters() if p.grad is not None]
    assert grads and sum(float(g.abs().sum()) for g in grads) > 0
