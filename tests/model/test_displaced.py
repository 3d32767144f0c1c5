"""SMPLX+D: offsets live in rest space and follow the body's blended rotations."""

import torch

from tests.conftest import random_params
from xavatar.body import lbs
from xavatar.model.displaced import DisplacedBody, vertex_rotations


def test_zero_offsets_reproduce_the_body(anny_body):
    v = anny_body.num_vertices
    model = DisplacedBody(anny_body, torch.zeros(v, 3), torch.full((v, 3), 0.5))
    p = random_params(anny_body, batch_size=2)
    with torch.no_grad():
        assert torch.allclose(model(p), anny_body(p).vertices, atol=1e-6)


def test_offsets_rotate_with_a_rigid_pose(anny_body):
    """Only a global rotation: every vertex's blended rotation is that rotation, so a
    rest-space offset d appears posed as R d."""
    gen = torch.Generator().manual_seed(1)
    v = anny_body.num_vertices
    offsets = torch.randn(v, 3, generator=gen) * 0.01
    model = DisplacedBody(anny_body, offsets, torch.zeros(v, 3))
    p = anny_body.zero_params(1)
    p.global_orient[:] = torch.tensor([0.3, -1.1, 0.4])
    with torch.no_grad():
        out = anny_body(p)
        got = model(p) - out.vertices
        rot = lbs.axis_angle_to_matrix(p.global_orient)[0]
        rots = vertex_rotations(anny_body, out.rest_transforms)[0]
    assert torch.allclose(rots, rot.expand_as(rots), atol=1e-5)
    assert torch.allclose(got[0], offsets @ rot.T, atol=1e-6)


def test_offsets_follow_articulation(anny_body):
    """With a bent pose the displacement is R_i d with R_i the vertex's blended rotation."""
    v = anny_body.num_vertices
    offsets = torch.zeros(v, 3)
    offsets[:, 1] = 0.02
    model = DisplacedBody(anny_body, offsets, torch.zeros(v, 3))
    p = random_params(anny_body, batch_size=1, scale=0.5, seed=4)
    with torch.no_grad():
        out = anny_body(p)
        rots = vertex_rotations(anny_body, out.rest_transforms)
        expected = out.vertices + (rots @ offsets[None, :, :, None])[..., 0]
        assert torch.allclose(model(p), expected, atol=1e-6)
        # articulated: the offsets are not all rotated the same way
        directions = (model(p) - out.vertices)[0] / 0.02
        assert directions.std(0).max() > 0.05
