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


def test_pre_blend_is_reused_only_for_the_same_transforms_and_weights():
    """Without autograd one blend serves every search of the same tfs tensor; a new tensor,
    an in-place change of tfs, or changed voxel logits each get a fresh (correct) blend."""
    field, tfs = _field(), _transforms(2)

    def fresh(t):
        return [lbs.blend_rows(w, t).flatten(-2) for w in field.voxel_weights()]

    with torch.no_grad():
        first = field.pre_blend(tfs)
        assert field.pre_blend(tfs) is first  # the same step's next search
        other = tfs.clone()
        assert field.pre_blend(other) is not first  # another tensor, equal values
        tfs[0, 1, 0, 3] += 0.5  # in place: the cached blend is stale
        for got, want in zip(field.pre_blend(tfs), fresh(tfs), strict=True):
            assert_close(got, want, rtol=0, atol=1e-12)
        kept = field.pre_blend(tfs)
        field.logits[1].add_(0.3)  # an optimiser step
        assert field.pre_blend(tfs) is not kept
        for got, want in zip(field.pre_blend(tfs), fresh(tfs), strict=True):
            assert_close(got, want, rtol=0, atol=1e-12)
    assert field.pre_blend(tfs) is not field.pre_blend(tfs)  # with autograd: never cached


def test_search_with_pre_blended_voxels_equals_search_with_blended_weights():
    field, tfs = _field(), _transforms(2, scale=0.3)
    g = torch.Generator().manual_seed(3)
    xc = (torch.rand(2, 60, 3, generator=g, dtype=torch.float64) - 0.5) * 1.2
    fast = ForwardDeformer(field, max_steps=40, tolerance=1e-10, divergence=10, chunk=100)
    slow = ForwardDeformer(_NoFastPath(field), max_steps=40, tolerance=1e-10, divergence=10)
    with torch.no_grad():
        xd = fast.forward_skinning(xc, tfs)
        # no autograd: the voxel field skins through its pre-blended transforms (rounding only)
        assert_close(xd, slow.forward_skinning(xc, tfs), rtol=0, atol=1e-12)
        assert_close(xd, lbs.linear_blend_skinning(xc, field(xc), tfs), rtol=0, atol=1e-12)
    bones = torch.tensor([0, 2, 4])
    a, b = fast.search(xd, tfs, bones), slow.search(xd, tfs, bones)
    assert_close(a[0], b[0], rtol=0, atol=1e-9)
    assert (a[1] == b[1]).all() and a[1].any(-1).float().mean() > 0.9
    err = (a[0] - xc[:, :, None]).norm(dim=-1)
    assert ((err < 1e-8) & a[1]).any(-1).float().mean() > 0.9


def test_fused_lookup_equals_the_eight_corner_sum_inside_and_outside_the_boxes():
    """grid_sample (no gradient taken) and the explicit corner sum (gradients, reference) give
    the same values, border clamping and part-box overrides included; the reference path is
    also what a gradient-taking call sees."""
    field = _field(torch.float32)
    grids, values = field.grids, [w.detach() for w in field.voxel_weights()]
    g = torch.Generator().manual_seed(4)
    x = torch.rand(500, 3, generator=g) * 2.8 - 1.4  # a fifth of them outside the body box
    with torch.no_grad():
        fused = grids.interpolate(values, x)
        reference = grids.interpolate(values, x, reference=True)
    assert_close(fused, reference, rtol=0, atol=1e-6)
    assert_close(fused.sum(-1), torch.ones(500), rtol=0, atol=1e-5)  # still weights
    xg = x.clone().requires_grad_(True)
    with_grad = grids.interpolate(values, xg)
    assert with_grad.requires_grad and with_grad.grad_fn is not None
    assert_close(with_grad.detach(), reference, rtol=0, atol=1e-6)
    assert grids.interpolate(values, x[:0]).shape == (0, values[0].shape[1])


def test_interpolation_gradient_matches_finite_differences():
    """The one-gather corner sum is differentiable in x and in the voxel values (float64)."""
    field = _field()
    g = torch.Generator().manual_seed(5)
    x = (torch.rand(6, 3, generator=g, dtype=torch.float64) - 0.5) * 1.5
    values = [torch.randn(v.shape, generator=g, dtype=torch.float64).requires_grad_(True)
              for v in field.voxel_weights()]  # fmt: skip
    xg = x.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: field.grids.interpolate(values, p), (xg,))
    assert torch.autograd.gradcheck(lambda v: field.grids.interpolate([v, *values[1:]], x),
                                    (values[0],))  # fmt: skip


def test_voxel_weights_computed_with_a_graph_serve_the_no_grad_search():
    """One hierarchical softmax per training step: the no-grad lookup reuses the grad-mode
    weights (detached) while the logits are unchanged, and recomputes once they change."""
    field = _field()
    with_graph = field.voxel_weights()
    with torch.no_grad():
        reused = field.voxel_weights()
    assert not reused[0].requires_grad
    assert reused[0].data_ptr() == with_graph[0].data_ptr()
    with torch.no_grad():
        field.logits[0].add_(0.1)
        fresh = field.voxel_weights()
    assert fresh[0].data_ptr() != with_graph[0].data_ptr()


def test_a_start_from_the_true_weights_is_the_root():
    """starts_from_weights with the weights a point was skinned with is its canonical point
    (exact LBS inverse), so a search from it converges at once; a non-finite start counts as
    not converged."""
    field, tfs = _field(), _transforms(2, scale=0.3)
    g = torch.Generator().manual_seed(6)
    xc = (torch.rand(2, 40, 3, generator=g, dtype=torch.float64) - 0.5) * 1.2
    deformer = ForwardDeformer(field, max_steps=30, tolerance=1e-10, divergence=10)
    with torch.no_grad():
        weights = field(xc)
        xd = deformer.forward_skinning(xc, tfs)
        starts = deformer.starts_from_weights(xd, tfs, weights)
        assert_close(starts, xc, rtol=0, atol=1e-12)
        starts[0, 3] = float("nan")
        cand, conv, res = deformer.search_from(xd, tfs, starts[:, :, None])
    assert cand.shape == (2, 40, 1, 3) and conv.shape == res.shape == (2, 40, 1)
    assert not conv[0, 3, 0] and torch.isinf(res[0, 3, 0])
    keep = torch.ones(2, 40, dtype=torch.bool)
    keep[0, 3] = False
    assert conv[..., 0][keep].all()
    assert_close(cand[..., 0, :][keep], xc[keep], rtol=0, atol=1e-9)
