"""What the avatar's fields are conditioned on (ModelConfig.condition)."""

import torch

from xavatar.model.avatar import XAvatar
from xavatar.model.config import ModelConfig

TINY = dict(shape_width=32, shape_depth=2, shape_skip=None, cond_embed=4, color_width=16,
            color_depth=2, color_skip=None, skinning="voxel", voxel_body_res=(6, 8, 6),
            voxel_part_res=(4, 4, 4))  # fmt: skip


def test_pose_condition_ignores_the_expression(anny_body):
    """SNARF's condition: body pose only; X-Avatar's: body pose and expression."""
    p = anny_body.zero_params(2)
    p.expression[1] = 0.7
    p.body_pose[:] = 0.2
    cond = anny_body.condition(p)
    x = anny_body.canonical_vertices[::500][None].expand(2, -1, -1)
    for condition, same in (("pose", True), ("pose_expression", False)):
        torch.manual_seed(0)
        avatar = XAvatar(ModelConfig(condition=condition, **TINY), anny_body)
        with torch.no_grad():
            for prm in avatar.shape_net.parameters():  # geometric init ignores the condition
                prm.normal_(0, 0.5)
            occ = avatar.canonical_occupancy(x, cond)
        # equal up to GEMM rounding (rows of one batch may round differently): 3e-8 seen
        gap = (occ[0] - occ[1]).abs().max().item()
        assert (gap < 1e-6) if same else (gap > 1e-4), (condition, gap)
        # the body-pose part still matters for both
        other = cond.clone()
        other[:, :3] += 0.5
        with torch.no_grad():
            assert (avatar.canonical_occupancy(x, other) - occ).abs().max() > 1e-4
