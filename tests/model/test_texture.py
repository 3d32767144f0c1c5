"""The texture feature grid: trilinear and exact on linear data, zero at the start (the texture
field starts as without it), trained through the colour MLP."""

import torch

from xavatar.methods import get_method
from xavatar.model.avatar import XAvatar
from xavatar.model.texture import FEATURE_SCALE, FeatureGrid


def test_feature_grid_interpolates_linear_data_exactly_and_gets_gradients():
    box = (torch.tensor([-1.0, -0.5, 0.0]), torch.tensor([1.0, 0.5, 2.0]), (5, 4, 6))
    grid = FeatureGrid([box], channels=2)
    assert grid(torch.rand(7, 3)).abs().max() == 0  # zero-initialised
    corners = grid.grids.centers(0)
    with torch.no_grad():  # features linear in x: trilinear interpolation reproduces them
        lin = torch.stack([corners @ torch.tensor([1.0, 2.0, -0.5]), corners[:, 1] + 3], -1)
        grid.values[0].copy_(lin / FEATURE_SCALE)
    gen = torch.Generator().manual_seed(0)
    x = box[0] + torch.rand(50, 3, generator=gen) * (box[1] - box[0])
    expected = torch.stack([x @ torch.tensor([1.0, 2.0, -0.5]), x[:, 1] + 3], -1)
    assert torch.allclose(grid(x), expected, atol=1e-5)
    assert grid(x.view(5, 10, 3)).shape == (5, 10, 2)
    grid(x).sum().backward()
    g = grid.values[0].grad
    # each point spreads weight 1 over its 8 corners, per channel
    assert torch.allclose(g.sum(0), torch.full((2,), 50.0 * FEATURE_SCALE))


def test_avatar_texture_reads_the_grid_and_starts_unchanged(anny_body):
    """With zero grid features the colours equal those of the same MLP weights without the
    grid columns' contribution; setting features changes colours only where they are set."""
    cfg = get_method("xavatar").config("quick").model
    assert cfg.color_grid_channels > 0  # on in the quick preset
    torch.manual_seed(0)
    avatar = XAvatar(cfg, anny_body)
    cond = torch.zeros(1, anny_body.condition_dim)
    head = anny_body.canonical_joints.detach()[anny_body.bone_names.index("head")]
    far = anny_body.canonical_vertices.detach()[anny_body.canonical_vertices[:, 1].argmin()]
    xc = torch.stack([head, far])[None]
    normals = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]])
    with torch.no_grad():
        before = avatar.color(xc, normals, cond)
        # features of the head box only (box 1 overrides the body box there)
        avatar.color_grid.values[1].fill_(0.5)
        after = avatar.color(xc, normals, cond)
    assert (after[0, 0] - before[0, 0]).abs().max() > 1e-3  # the head's colour moved
    assert torch.allclose(after[0, 1], before[0, 1])  # a foot, outside the head box, did not
