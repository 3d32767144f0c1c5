"""The SDF geometry of RGB-D avatars (seed §2.6): sign and eikonal property of the head, a
sphere learned from surface points alone, min-pooling over correspondence candidates."""

import math

import pytest
import torch

from xavatar.methods import get_method
from xavatar.model.avatar import SDF_SCALE, XAvatar
from xavatar.model.networks import ImplicitMLP
from xavatar.train.losses import eikonal_loss, sdf_surface_loss


def _sphere_points(n, radius, gen):
    d = torch.randn(n, 3, generator=gen)
    return d / d.norm(dim=-1, keepdim=True) * radius


def test_sdf_head_learns_a_sphere_from_surface_points_and_eikonal():
    """L1 on the SDF of on-surface points + eikonal off the surface (the RGB-D objective)
    recovers the sphere's signed distance, inside negative, |∇| ≈ 1 — at points never seen."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    radius = 0.6
    net = ImplicitMLP(3, 1, 64, 3, frequencies=0, geometric_init="sdf")
    f = lambda x: net(x)[..., 0]  # noqa: E731
    # the geometric init is already a sphere's SDF: negative at the centre, positive far out
    assert f(torch.zeros(1, 3)) < 0 and f(torch.full((1, 3), 2.0)) > 0
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    for _ in range(400):
        surf = _sphere_points(512, radius, gen)
        off = (torch.rand(512, 3, generator=gen) * 2 - 1) * 1.2
        sdf = f(surf)
        loss = sdf_surface_loss(sdf, torch.ones_like(sdf, dtype=torch.bool))
        loss = loss + 0.5 * eikonal_loss(f, off)
        opt.zero_grad()
        loss.backward()
        opt.step()
    test = (torch.rand(2000, 3, generator=gen) * 2 - 1) * 1.0
    true = test.norm(dim=-1) - radius
    with torch.no_grad():
        pred = f(test)
    err = (pred - true).abs().mean()
    assert err < 0.02, err  # mean error under 2 cm over a 2 m box
    assert ((pred < 0) == (true < 0))[true.abs() > 0.05].all()
    assert eikonal_loss(f, test) < 0.01


def test_eikonal_loss_is_zero_for_a_distance_and_matches_hand_value():
    x = torch.randn(100, 3) + 3.0
    assert eikonal_loss(lambda p: p.norm(dim=-1) - 1.0, x) < 1e-10
    # 2·|x|: gradient norm 2 everywhere → (2 − 1)² = 1
    assert torch.isclose(eikonal_loss(lambda p: 2 * p.norm(dim=-1), x), torch.tensor(1.0))


def test_sdf_surface_loss_masks_points():
    sdf = torch.tensor([[0.01, -0.03, 5.0]])
    mask = torch.tensor([[True, True, False]])
    assert torch.isclose(sdf_surface_loss(sdf, mask), torch.tensor(0.02))


@pytest.fixture(scope="module")
def sdf_avatar(anny_body):
    cfg = get_method("xavatar").config("quick", "rgbd")
    assert cfg.model.geometry == "sdf"
    torch.manual_seed(0)
    return XAvatar(cfg.model, anny_body)


def test_sdf_avatar_with_the_body_prior_starts_as_the_body_sdf(sdf_avatar, anny_body):
    """With the body prior an SDF avatar is the canonical body's signed distance plus a
    residual that starts near zero: at body vertices |sdf| is millimetres, inside negative."""
    cond = torch.zeros(1, anny_body.condition_dim)
    v = anny_body.canonical_vertices.detach()[None, ::50]
    with torch.no_grad():
        on = sdf_avatar.canonical_sdf(v, cond)
        inside = sdf_avatar.canonical_sdf(anny_body.canonical_joints.detach()[None], cond)
    assert on.abs().median() < 0.01, on.abs().median()
    assert (inside < 0.005).float().mean() > 0.9  # joints lie inside (or at the surface)
    assert inside.min() < -0.05, inside.min()  # the pelvis and spine: centimetres inside
    # the score the shared code reads is −SDF_SCALE · sdf
    with torch.no_grad():
        score = sdf_avatar.canonical_occupancy(v, cond)
    assert torch.allclose(score, -SDF_SCALE * on, atol=1e-4)


def test_canonical_sdf_needs_an_sdf_avatar(anny_body):
    cfg = get_method("xavatar").config("quick")
    with pytest.raises(ValueError, match="SDF avatar"):
        XAvatar(cfg.model, anny_body).canonical_sdf(torch.zeros(1, 4, 3),
                                                    torch.zeros(1, anny_body.condition_dim))


def test_query_min_pools_the_sdf_over_converged_candidates(sdf_avatar, anny_body):
    """Each deformed point's value is the smallest SDF among its converged canonical
    candidates (seed §2.6: min instead of max pooling), and xc is that candidate."""
    gen = torch.Generator().manual_seed(1)
    params = anny_body.zero_params(1)
    params.body_pose.copy_(torch.randn(params.body_pose.shape, generator=gen) * 0.3)
    with torch.no_grad():
        posed = anny_body(params)
        cond = anny_body.condition(params)
    tfs = posed.bone_transforms
    v = posed.vertices[:, ::40]
    xd = v + torch.randn(v.shape, generator=gen) * 0.02
    with torch.no_grad():
        out = sdf_avatar.query(xd, cond, tfs)
        cand, conv, _ = sdf_avatar.deformer.search(xd, tfs, sdf_avatar.bones("full"))
        sdf = sdf_avatar.canonical_sdf(cand, cond)  # (1, N, I)
    sdf = torch.where(conv, sdf, torch.full_like(sdf, math.inf))
    best, arg = sdf.min(-1)
    ok = conv.any(-1)
    several = conv.sum(-1) > 1
    assert ok.float().mean() > 0.9 and several.sum() > 10  # the check has teeth
    got = out["logits"] / -SDF_SCALE
    assert torch.allclose(got[ok], best[ok], atol=1e-5)
    chosen = torch.gather(cand, 2, arg[..., None, None].expand(-1, -1, 1, 3)).squeeze(2)
    assert torch.allclose(out["xc"][ok], chosen[ok], atol=1e-6)
