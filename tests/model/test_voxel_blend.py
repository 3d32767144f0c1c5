"""The voxel field's pre-blend fast path against the reference blend, and the deformer's two
paths (pre-blended voxels vs blending interpolated weights) against each other."""

import torch
from torch.testing import assert_close

from xavatar.body import lbs
from xavatar.model.deformer import ForwardDeformer
from xavatar.model.skinning import VoxelSkinningField

PARENTS = [-1, 0, 1, 2, 1, 0]


def _field(dtype=torch.float64):
    """A small voxel field with a body box and two overlapping part boxes, random logits."""
    boxes = [
        (torch.tensor([-1.0, -1.0, -1.0]), torch.tensor([1.0, 1.0, 1.0]), (5, 6, 7)),
        (torch.tensor([0.2, -0.3, -0.2]), torch.tensor([0.9, 0.4, 0.5]), (4, 5, 3)),
        (torch.tensor([-0.8, 0.1, -0.5]), torch.tensor([0.3, 0.9, 0.1]), (3, 3, 4)),
    ]
    field = VoxelSkinningField(PARENTS, boxes).to(dtype)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in field.logits:
            p.copy_(torch.randn(p.shape, generator=g, dtype=dtype) * 0.1)
    field.clear_cache()
    return field


def _transforms(b, dtype=torch.float64, scale=0.4, seed=1):
    g = torch.Generator().manual_seed(seed)
    j = len(PARENTS)
    rot = lbs.axis_angle_to_matrix(torch.randn(b, j, 3, generator=g, dtype=dtype) * scale)
    return lbs.make_transform(rot, torch.randn(b, j, 3, generator=g, dtype=dtype) * 0.1)


def test_pre_blend_fast_path_matches_reference_blend_per_point():
    """blended_at(pre_blend(tfs), x, batch) = Σ_j w_j(x) B_j of the frame of each row, for
    points inside and outside every box (border clamping) and rows of 3 frames in any order."""
    field, tfs = _field(), _transforms(3)
    g = torch.Generator().manual_seed(2)
    x = torch.rand(300, 3, generator=g, dtype=torch.float64) * 2.6 - 1.3
    for batch in (
        torch.randint(0, 3, (300,), generator=g),  # unsorted
        torch.arange(3).repeat_interleave(100),  # the deformer's contiguous blocks
        torch.full((300,), 2),
    ):
        fast = field.blended_at(field.pre_blend(tfs), x, batch)
        assert fast.shape == (300, 3, 4)
        for k in range(0, 300, 7):  # the reference, one point at a time
            b = int(batch[k])
            ref = lbs.blend_transforms(field(x[k : k + 1]), tfs[b : b + 1])[0, 0, :3]
            assert_close(fast[k], ref, rtol=0, atol=1e-12)
        ref_all = lbs.blend_transforms(field(x), tfs)[batch, torch.arange(300), :3]
        assert_close(fast, ref_all, rtol=0, atol=1e-12)
        assert_close(
            fast, ForwardDeformer._blend(field(x), tfs, batch), rtol=0, atol=1e-12
        )  # weights-then-blend through the grouped kernel


class _NoFastPath(torch.nn.Module):
    """The same field seen as a generic one (no pre_blend): the deformer blends weights."""

    def __init__(self, field):
        super().__init__()
        self.field = field

    def forward(self, x):
        return self.field(x)


def test_search_with_pre_blended_voxels_equals_search_with_blended_weights():
    field, tfs = _field(), _transforms(2, scale=0.3)
    g = torch.Generator().manual_seed(3)
    xc = (torch.rand(2, 60, 3, generator=g, dtype=torch.float64) - 0.5) * 1.2
    fast = ForwardDeformer(field, max_steps=40, tolerance=1e-10, divergence=10, chunk=100)
    slow = ForwardDeformer(_NoFastPath(field), max_steps=40, tolerance=1e-10, divergence=10)
    with torch.no_grad():
        xd = fast.forward_skinning(xc, tfs)
        assert_close(xd, slow.forward_skinning(xc, tfs), rtol=0, atol=0)
        assert_close(xd, lbs.linear_blend_skinning(xc, field(xc), tfs), rtol=0, atol=1e-12)
    bones = torch.tensor([0, 2, 4])
    a, b = fast.search(xd, tfs, bones), slow.search(xd, tfs, bones)
    assert_close(a[0], b[0], rtol=0, atol=1e-9)
    assert (a[1] == b[1]).all() and a[1].any(-1).float().mean() > 0.9
    err = (a[0] - xc[:, :, None]).norm(dim=-1)
    assert ((err < 1e-8) & a[1]).any(-1).float().mean() > 0.9
