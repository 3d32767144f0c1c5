import torch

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
