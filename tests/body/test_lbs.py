import itertools

import pytest
import torch
from torch.testing import assert_close

from xavatar.body import lbs


def _random_rigid(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    rot = lbs.axis_angle_to_matrix(torch.randn(n, 3, generator=g, dtype=torch.float64))
    return lbs.make_transform(rot, torch.randn(n, 3, generator=g, dtype=torch.float64))


def test_axis_angle_round_trip():
    aa = torch.randn(100, 3, dtype=torch.float64)
    aa = aa / aa.norm(dim=-1, keepdim=True) * torch.rand(100, 1, dtype=torch.float64) * 3.0
    back = lbs.matrix_to_axis_angle(lbs.axis_angle_to_matrix(aa))
    assert torch.allclose(back, aa, atol=1e-10)
    r = lbs.axis_angle_to_matrix(aa)
    assert torch.allclose(
        r @ r.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(100, 3, 3), atol=1e-12
    )


def test_invert_rigid_matches_general_inverse():
    t = _random_rigid(50)
    assert torch.allclose(lbs.invert_rigid(t), torch.linalg.inv(t), atol=1e-12)


def test_rotation_about_keeps_center_fixed():
    t = _random_rigid(10)
    center = torch.randn(10, 3, dtype=torch.float64)
    about = lbs.rotation_about(t[:, :3, :3], center)
    moved = lbs.apply_transform(about, center.unsqueeze(1)).squeeze(1)
    assert torch.allclose(moved, center, atol=1e-12)


def test_lbs_matches_naive_per_point_reference():
    b, n, j = 2, 40, 5
    g = torch.Generator().manual_seed(1)
    points = torch.randn(b, n, 3, generator=g, dtype=torch.float64)
    weights = torch.softmax(torch.randn(b, n, j, generator=g, dtype=torch.float64), -1)
    transforms = _random_rigid(b * j).view(b, j, 4, 4)
    fast = lbs.linear_blend_skinning(points, weights, transforms)
    naive = torch.zeros_like(points)
    for bi in range(b):
        for ni in range(n):
            m = sum(weights[bi, ni, ji] * transforms[bi, ji] for ji in range(j))
            naive[bi, ni] = (m @ torch.cat([points[bi, ni], torch.ones(1, dtype=torch.float64)]))[
                :3
            ]
    assert torch.allclose(fast, naive, atol=1e-12)
    blended = lbs.blend_transforms(weights, transforms)
    assert torch.allclose(
        lbs.apply_transform(blended, points.unsqueeze(-2)).squeeze(-2), naive, atol=1e-12
    )


def _reference_rows(weights, transforms):
    """Slow, obviously-correct blend: one Σ_j w_j T_j per point, batch shape S = leading dims
    of ``transforms`` (weights (N, J) are shared by every frame) → (*S, N, 4, 4)."""
    s, n = transforms.shape[:-3], weights.shape[-2]
    weights = weights.expand(*s, *weights.shape[-2:])
    out = torch.zeros(*s, n, 4, 4, dtype=transforms.dtype)
    for idx in itertools.product(*(range(k) for k in s)):
        for i in range(n):
            out[idx + (i,)] = sum(
                weights[idx + (i, j)] * transforms[idx + (j,)] for j in range(weights.shape[-1])
            )
    return out


def _reference_skin(points, blended):
    """x' = (M [x, 1])[:3] point by point, for blended M (..., 4, 4) and points (..., 3)."""
    ones = torch.ones(*points.shape[:-1], 1, dtype=points.dtype)
    return (blended @ torch.cat([points, ones], -1).unsqueeze(-1)).squeeze(-1)[..., :3]


@pytest.mark.parametrize("batch", [(), (2,), (2, 3)])
@pytest.mark.parametrize("shared", [False, True])
def test_kernel_matches_reference_over_batch_shapes(batch, shared):
    n, j = 7, 5
    g = torch.Generator().manual_seed(2)
    transforms = _random_rigid(max(1, torch.Size(batch).numel()) * j, seed=3).view(*batch, j, 4, 4)
    w_shape = (n, j) if shared else (*batch, n, j)
    weights = torch.softmax(torch.randn(w_shape, generator=g, dtype=torch.float64), -1)
    points = torch.randn(*batch, n, 3, generator=g, dtype=torch.float64)
    ref = _reference_rows(weights, transforms)
    rows = lbs.blend_rows(weights, transforms)
    assert rows.shape == (*batch, n, 3, 4)
    assert_close(rows, ref[..., :3, :], rtol=0, atol=1e-12)
    assert_close(lbs.blend_transforms(weights, transforms), ref, rtol=0, atol=1e-12)
    skinned = _reference_skin(points, ref)
    assert_close(lbs.skin_points(points, rows), skinned, rtol=0, atol=1e-12)
    assert_close(
        lbs.linear_blend_skinning(points, weights, transforms), skinned, rtol=0, atol=1e-12
    )
    if shared and batch:  # canonical points (N, 3) shared by every frame
        assert_close(
            lbs.linear_blend_skinning(points[(0,) * len(batch)], weights, transforms),
            _reference_skin(points[(0,) * len(batch)].expand_as(points), ref),
            rtol=0,
            atol=1e-12,
        )


def _frames_setup(k=40, b=3, j=6, seed=4):
    g = torch.Generator().manual_seed(seed)
    weights = torch.softmax(torch.randn(k, j, generator=g, dtype=torch.float64), -1)
    transforms = _random_rigid(b * j, seed=seed).view(b, j, 4, 4)
    return weights, transforms, g


def _reference_per_row(weights, transforms, batch):
    return torch.stack(
        [
            sum(weights[r, i] * transforms[batch[r], i] for i in range(weights.shape[1]))[:3]
            for r in range(weights.shape[0])
        ]
    )


@pytest.mark.parametrize("order", ["sorted", "skip", "unsorted", "one_frame", "blocks"])
def test_per_frame_blend_matches_reference_in_any_row_order(order):
    weights, transforms, g = _frames_setup()
    k = weights.shape[0]
    if order == "sorted":  # the deformer's layout: contiguous blocks per frame
        batch = torch.arange(3).repeat_interleave(torch.tensor([10, 25, 5]))
    elif order == "unsorted":
        batch = torch.randint(0, 3, (k,), generator=g)
        batch[:3] = torch.tensor([2, 0, 1])
    elif order == "skip":  # sorted blocks, frame 1 absent
        batch = torch.tensor([0] * 15 + [2] * 25)
    elif order == "one_frame":
        batch = torch.full((k,), 1)
    else:  # contiguous blocks, not sorted: frame 0 comes back after frame 2
        batch = torch.tensor([0] * 10 + [2] * 20 + [0] * 10)
    out = lbs.blend_rows_per_frame(weights, transforms, batch)
    assert out.shape == (k, 3, 4)
    assert_close(out, _reference_per_row(weights, transforms, batch), rtol=0, atol=1e-12)


def test_per_frame_calls_each_frame_once_with_rows_in_order():
    rows = torch.arange(12.0)[:, None]
    batch = torch.tensor([2, 0, 2, 1, 0, 0, 2, 1, 1, 0, 2, 2])
    seen = {}

    def fn(b, r):
        assert b not in seen
        seen[b] = r[:, 0].tolist()
        return torch.stack([r[:, 0], torch.full_like(r[:, 0], b)], -1)

    out = lbs.per_frame(fn, rows, batch)
    assert_close(out, torch.stack([rows[:, 0], batch.float()], -1))
    for b in range(3):
        assert seen[b] == (batch == b).nonzero().squeeze(-1).float().tolist()
    empty = lbs.blend_rows_per_frame(
        torch.zeros(0, 4), torch.eye(4).expand(1, 4, 4, 4), torch.zeros(0, dtype=torch.long)
    )
    assert empty.shape == (0, 3, 4)


def test_kernel_gradients_match_finite_differences():
    weights, transforms, g = _frames_setup(k=9, b=3, j=4)
    batch = torch.tensor([1, 0, 2, 2, 0, 1, 1, 0, 2])
    points = torch.randn(9, 3, generator=g, dtype=torch.float64)
    w, t, x = (v.clone().requires_grad_(True) for v in (weights, transforms, points))
    assert torch.autograd.gradcheck(
        lambda w, t, x: lbs.skin_points(x, lbs.blend_rows_per_frame(w, t, batch)), (w, t, x)
    )
    assert torch.autograd.gradcheck(
        lambda w, t, x: lbs.linear_blend_skinning(x.view(3, 3, 3), w.view(3, 3, 4), t), (w, t, x)
    )


def test_forward_kinematics_composes_chain():
    parents = [-1, 0, 1, 1]
    local = _random_rigid(4).unsqueeze(0)
    world = lbs.forward_kinematics(local, parents)
    assert torch.allclose(world[0, 2], local[0, 0] @ local[0, 1] @ local[0, 2], atol=1e-12)
    assert torch.allclose(world[0, 3], local[0, 0] @ local[0, 1] @ local[0, 3], atol=1e-12)


def test_conjugate_changes_frame_consistently():
    t = _random_rigid(3)
    change = lbs.axis_angle_to_matrix(torch.tensor([-torch.pi / 2, 0, 0], dtype=torch.float64))
    x = torch.randn(3, 7, 3, dtype=torch.float64)
    lhs = lbs.apply_transform(lbs.conjugate(t, change), x @ change.T)
    rhs = lbs.apply_transform(t, x) @ change.T
    assert torch.allclose(lhs, rhs, atol=1e-12)
