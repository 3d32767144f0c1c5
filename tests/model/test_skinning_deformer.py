import pytest
import torch

from tests.conftest import random_params
from xavatar.body import PartLabel
from xavatar.body.lbs import axis_angle_to_matrix, forward_kinematics, make_transform
from xavatar.body.parts import GROUP_OF_PART
from xavatar.model.avatar import _part_boxes
from xavatar.model.config import ModelConfig
from xavatar.model.deformer import ForwardDeformer
from xavatar.model.networks import ImplicitMLP, PositionalEncoding
from xavatar.model.skinning import HierarchicalSoftmax, MLPSkinningField, VoxelSkinningField
from xavatar.train.init import template_weight_fn
from xavatar.train.rig import BODY_ONLY_SPREAD, make_rig


@pytest.fixture(scope="module")
def anny_voxel_field(anny_body):
    cfg = ModelConfig(skinning="voxel", voxel_body_res=(20, 40, 32), voxel_part_res=(12, 12, 12))
    field = VoxelSkinningField(anny_body.parents, _part_boxes(anny_body, cfg))
    field.fit_to(template_weight_fn(anny_body))
    return field


def test_hierarchical_softmax_is_a_distribution_and_invertible(anny_body, smplx_body):
    for body in (anny_body, smplx_body):
        hs = HierarchicalSoftmax(body.parents)
        logits = torch.randn(500, 2 * body.num_bones) * 5
        w = hs(logits)
        assert w.shape == (500, body.num_bones)
        assert (w >= 0).all() and torch.allclose(w.sum(-1), torch.ones(500), atol=1e-5)
        assert torch.allclose(w, hs.forward_reference(logits), atol=1e-6)  # fast == reference
        target = body.skinning_weights[::37]
        back = hs(hs.inverse(target.double()).double())
        assert (back - target.double()).abs().max() < 1e-4


def test_body_only_initialisation_gives_rigid_hands(anny_body):
    """The SNARF baseline's start: a field fitted to the body-only rig puts only the even
    ``BODY_ONLY_SPREAD`` on the finger bones at the hand surface (it must learn them), unlike
    the full template fit."""
    cfg = ModelConfig(skinning="voxel", voxel_body_res=(20, 40, 32), voxel_part_res=(12, 12, 12))
    hand = anny_body.canonical_vertices[anny_body.part_labels == PartLabel.LEFT_HAND]
    group = anny_body.bone_groups["left_hand"]
    wrist, fingers = group[0], group[1:]
    fits = {}
    for body_only in (False, True):
        field = VoxelSkinningField(anny_body.parents, _part_boxes(anny_body, cfg))
        field.fit_to(
            template_weight_fn(
                anny_body, rig=make_rig(anny_body, "body_only" if body_only else "full")
            )
        )
        fits[body_only] = field(hand)
    spread = BODY_ONLY_SPREAD
    hand_mass = fits[True][:, group].sum(-1)  # < 1 near the wrist, where the forearm blends in
    finger_mass = fits[True][:, fingers].sum(-1)
    assert (finger_mass - spread * hand_mass).abs().max() < 2e-3  # even share, not learned yet
    assert fits[True][:, fingers].std(-1).max() < 1e-3
    assert fits[True][:, wrist].mean() > 0.95 - spread
    assert fits[False][:, fingers].sum(-1).mean() > 0.5


def test_voxel_field_reproduces_template_weights_on_the_surface(anny_body, anny_voxel_field):
    v = anny_body.canonical_vertices[::5]
    w = anny_voxel_field(v)
    target = anny_body.skinning_weights[::5]
    assert (w.sum(-1) - 1).abs().max() < 1e-5
    l1 = (w - target).abs().sum(-1)  # L1 over bones (0 … 2)
    assert l1.median() < 0.15 and l1.mean() < 0.35  # a 3-5 cm grid blurs weights at the seams
    hands = anny_body.part_labels[::5] == PartLabel.LEFT_HAND
    top = w[hands].argmax(-1)
    assert (top == target[hands].argmax(-1)).float().mean() > 0.8  # finger-level detail kept


def test_broyden_recovers_canonical_points_with_part_aware_init(anny_body, anny_voxel_field):
    """Known skinning (voxel field), random poses: every posed surface point is found again."""
    deformer = ForwardDeformer(anny_voxel_field, max_steps=50, tolerance=1e-5)
    idx = torch.arange(0, anny_body.num_vertices, 7)
    xc_true = anny_body.canonical_vertices[idx][None].expand(2, -1, -1).contiguous()
    labels = anny_body.part_labels[idx]
    params = random_params(anny_body, batch_size=2, scale=0.2, expression=False)
    tfs = anny_body(params).bone_transforms
    with torch.no_grad():
        xd = deformer.forward_skinning(xc_true, tfs)
    found = torch.zeros(2, len(idx), dtype=torch.bool)
    for lab in PartLabel:
        sel = labels == lab
        bones = anny_body.bone_groups[GROUP_OF_PART[lab]]
        cand, conv, _ = deformer.search(xd[:, sel], tfs, bones)
        err = (cand - xc_true[:, sel, None]).norm(dim=-1)
        found[:, sel] = ((err < 1e-4) & conv).any(-1)
    assert found.float().mean() >= 0.99, f"recovered {found.float().mean():.4f}"


def test_part_aware_init_needs_fewer_candidates_than_all_bones(anny_body, anny_voxel_field):
    deformer = ForwardDeformer(anny_voxel_field, max_steps=50)
    idx = (anny_body.part_labels == PartLabel.LEFT_HAND).nonzero().squeeze(-1)[::8]
    xc_true = anny_body.canonical_vertices[idx][None]
    p = anny_body.zero_params(1)
    p.left_hand_pose.normal_(0, 0.2)
    tfs = anny_body(p).bone_transforms
    with torch.no_grad():
        xd = deformer.forward_skinning(xc_true, tfs)
    for group in ("left_hand", "full"):
        cand, conv, _ = deformer.search(xd, tfs, anny_body.bone_groups[group])
        err = (cand - xc_true[:, :, None]).norm(dim=-1)
        assert ((err < 1e-4) & conv).any(-1).float().mean() > 0.9, group
    assert len(anny_body.bone_groups["left_hand"]) < len(anny_body.bone_groups["full"]) / 2


def _chain(dtype=torch.float64):
    """A 3-bone chain along +x with a smooth MLP skinning field (double precision)."""
    torch.manual_seed(0)
    parents = [-1, 0, 1]
    field = MLPSkinningField(parents, width=16, depth=2).to(dtype)
    heads = torch.tensor([[0.0, 0, 0], [0.3, 0, 0], [0.6, 0, 0]], dtype=dtype)
    rot = axis_angle_to_matrix(
        torch.tensor([[0, 0, 0.1], [0, 0.2, 0.3], [0.1, 0, -0.4]], dtype=dtype)
    )
    local = []
    for j in range(3):
        off = heads[j] - (heads[parents[j]] if j else 0)
        t = make_transform(rot[j], torch.zeros(3, dtype=dtype))
        shift = make_transform(torch.eye(3, dtype=dtype), off)
        back = make_transform(torch.eye(3, dtype=dtype), -heads[j])
        local.append((shift, t, back))
    world = forward_kinematics(torch.stack([s @ t for s, t, _ in local])[None], parents)
    tfs = world @ torch.stack([b for _, _, b in local])[None]  # rest → posed
    return field, tfs


def test_implicit_gradient_matches_finite_differences():
    field, tfs = _chain()
    deformer = ForwardDeformer(field, max_steps=100, tolerance=1e-12, divergence=10)
    torch.manual_seed(1)
    xc_true = torch.rand(1, 20, 3, dtype=torch.float64) * torch.tensor([0.8, 0.1, 0.1]) - 0.05
    with torch.no_grad():
        xd = deformer.forward_skinning(xc_true, tfs)
    probe = torch.randn(1, 20, 3, dtype=torch.float64)
    param = next(p for n, p in field.named_parameters() if "original1" in n or "weight" in n)

    def roots():
        cand, conv, _ = deformer.search(xd, tfs, torch.tensor([0, 1, 2]))
        err = (cand - xc_true[:, :, None]).norm(dim=-1)
        return torch.gather(cand, 2, err.argmin(-1)[..., None, None].expand(-1, -1, 1, 3)).squeeze(
            2
        )

    xc = deformer.implicit_correction(roots(), tfs)
    assert (xc - xc_true).abs().max() < 1e-8
    (grad,) = torch.autograd.grad((xc * probe).sum(), param)
    flat = param.detach().view(-1)
    k = int(grad.abs().view(-1).argmax())
    eps = 1e-4
    vals = []
    for sign in (1, -1):
        with torch.no_grad():
            flat[k] += sign * eps
            # the true root moves with the field: re-derive it from the unchanged x_d
            xc_true_saved = xc_true.clone()
            r = roots_from(deformer, xd, tfs, xc_true_saved)
            vals.append((r * probe).sum())
            flat[k] -= sign * eps
    fd = (vals[0] - vals[1]) / (2 * eps)
    assert abs(grad.view(-1)[k] - fd) < 1e-4 * abs(fd) + 1e-9, (grad.view(-1)[k], fd)


def roots_from(deformer, xd, tfs, near):
    cand, conv, _ = deformer.search(xd, tfs, torch.tensor([0, 1, 2]))
    err = (cand - near[:, :, None]).norm(dim=-1)
    return torch.gather(cand, 2, err.argmin(-1)[..., None, None].expand(-1, -1, 1, 3)).squeeze(2)


def test_geometric_init_is_a_sphere_and_pe_sizes():
    pe = PositionalEncoding(3, 4)
    assert pe(torch.zeros(2, 3)).shape == (2, 27) and pe.out_dim == 27
    net = ImplicitMLP(3, 1, 64, 4, frequencies=4, cond_dim=5, cond_embed=4, skip=2,
                      geometric_init="occupancy")  # fmt: skip
    cond = torch.randn(1, 5)
    inside = net(torch.zeros(1, 3), cond)
    outside = net(torch.tensor([[1.8, 0, 0]]), cond)
    assert inside.item() > 0 > outside.item()
    # the condition does not change the initial shape (its layer-0 columns start at zero)
    assert torch.allclose(net(torch.zeros(1, 3), cond * 10), inside, atol=1e-5)


def test_support_distance_empties_canonical_space_far_from_the_body(anny_body):
    """However large the learned residual, canonical points beyond the support are empty;
    near the body the residual still decides."""
    from xavatar.methods import get_method
    from xavatar.model.avatar import XAvatar

    cfg = get_method("xavatar").config("quick").model
    cfg.support_distance = 0.1
    avatar = XAvatar(cfg, anny_body)
    with torch.no_grad():
        avatar.shape_net.layers[-1].bias.fill_(1000.0)  # "occupied everywhere"
    cano = anny_body.canonical_vertices
    normals = torch.zeros_like(cano)  # outward: away from the body's centre line
    normals[:, 0] = torch.sign(cano[:, 0]) + (cano[:, 0] == 0).float()
    hand = cano[anny_body.part_labels == PartLabel.LEFT_HAND].mean(0)
    out = torch.tensor([torch.sign(hand[0]).item() * 0.2, 0.0, 0.0])
    far = torch.stack([hand + out, cano.mean(0) + torch.tensor([0.0, 0.0, 0.3])])
    near = cano[:5] + 0.03 * normals[:5]
    cond = torch.zeros(1, anny_body.condition_dim)
    with torch.no_grad():
        assert (avatar.canonical_occupancy(far[None], cond) < 0).all()
        assert (avatar.canonical_occupancy(near[None], cond) > 0).all()
        avatar.prior.support = None
        assert (avatar.canonical_occupancy(far[None], cond) > 0).all()


def test_voxel_total_variation_matches_hand_computed_values():
    """A constant field has TV 0; a two-bone ramp along x over W voxels has, per voxel pair,
    Σ_bones (1/(W−1))² = 2/(W−1)² on the x axis and 0 on the others; descending the term
    smooths a noisy field."""
    res = (3, 4, 6)  # D (z), H (y), W (x)
    box = (torch.zeros(3), torch.ones(3), res)
    field = VoxelSkinningField([-1, 0], [box])
    field.fit_to(lambda x: torch.tensor([[0.3, 0.7]]).expand(len(x), -1))
    assert field.total_variation().item() < 1e-10
    field.fit_to(lambda x: torch.stack([x[:, 0], 1 - x[:, 0]], -1))
    expected = 2 / (res[2] - 1) ** 2
    assert abs(field.total_variation().item() - expected) < 1e-4 * expected
    torch.manual_seed(0)
    with torch.no_grad():
        field.logits[0].normal_(0, 0.1)  # noisy voxels (effective logits ×20)
    field.clear_cache()
    noisy = field.total_variation().item()
    opt = torch.optim.Adam(field.parameters(), lr=1e-2)
    for _ in range(20):
        field.clear_cache()
        loss = field.total_variation()
        opt.zero_grad()
        loss.backward()
        opt.step()
    field.clear_cache()
    assert field.total_variation().item() < 0.5 * noisy
