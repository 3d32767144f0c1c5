"""Skinning initialisation: diffusing the body's weights into free space."""

import torch

from xavatar.train.init import diffuse_weights


def test_diffusion_is_the_harmonic_blend_between_fixed_voxels():
    """A 1-D row of voxels whose ends are fixed to bone 0 and bone 1: the free voxels converge
    to the linear ramp between them (the harmonic function in 1-D), rows sum to 1, and the
    fixed voxels keep their values exactly."""
    res = (1, 1, 11)  # D, H, W: a row along x
    w = torch.zeros(11, 2)
    w[:, 0] = 1.0  # everything starts as bone 0 (the nearest-limb start)
    w[-1] = torch.tensor([0.0, 1.0])
    fixed = torch.zeros(11, dtype=torch.bool)
    fixed[0] = fixed[-1] = True
    out = diffuse_weights(w, res, fixed, iterations=2000)
    ramp = torch.linspace(0, 1, 11)
    assert torch.allclose(out[:, 1], ramp, atol=1e-3)
    assert torch.allclose(out.sum(-1), torch.ones(11), atol=1e-6)
    assert torch.equal(out[fixed], w[fixed])
    # zero iterations change nothing
    assert torch.equal(diffuse_weights(w, res, fixed, 0), w)
