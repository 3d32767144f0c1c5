"""The bone/joint priors of the skinning losses, full rig and body-only (SNARF baseline)."""

import pytest
import torch

from xavatar.train.losses import BodyPriors
from xavatar.train.rig import body_only_bone_map, make_rig


@pytest.mark.parametrize("name", ["anny", "smplx"])
def test_body_only_priors_have_no_hand_or_face_joint_targets(name, request):
    body = request.getfixturevalue(f"{name}_body")
    full, body_only = BodyPriors(body), BodyPriors(body, rig=make_rig(body, "body_only"))
    # full rig: one target per non-root joint, half on the bone and half on its parent
    assert full.joint_targets.shape == (body.num_bones - 1, body.num_bones)
    assert torch.allclose(full.joint_targets.sum(-1), torch.ones(body.num_bones - 1))
    folded = [j for j, t in enumerate(body_only_bone_map(body)) if t != j]
    hands = body.bone_groups["left_hand"].tolist() + body.bone_groups["right_hand"].tolist()
    assert len(folded) == len(hands) - 2 + 3  # fingers of both hands + jaw and two eyes
    assert full.joint_targets[:, folded].sum() > 0
    # body-only: those joints are gone, and no remaining target weighs a folded bone
    assert len(body_only.joints) == body.num_bones - 1 - len(folded)
    assert body_only.joint_targets[:, folded].abs().sum() == 0
    kept = [c for c in range(1, body.num_bones) if c not in folded]
    assert torch.equal(body_only.joints, body.canonical_joints[kept])


def test_color_loss_trains_the_texture_field_alone(tiny_subject, anny_body):
    """The RGB term's gradient reaches the texture MLP and its feature grid and nothing else:
    colour errors never move the skinning or the geometry (seed §2.7); the face normal term
    of the same step still trains the geometry.  The L1 is a mean over channels."""
    import numpy as np

    from tests.conftest import small_config
    from xavatar.data.xhumans import Subject
    from xavatar.model.avatar import XAvatar
    from xavatar.train.data import load_frames, sample_batch
    from xavatar.train.losses import color_loss
    from xavatar.train.trainer import TrainStep

    config = small_config()
    torch.manual_seed(0)
    avatar = XAvatar(config.model, anny_body)
    frames = load_frames(Subject.open(tiny_subject), "train", anny_body)[:2]
    assert all(f.color_pool is not None for f in frames)  # the subject has atlases
    batch = sample_batch(frames, 300, 0.01, np.random.default_rng(0), True, 20, 60, 0.25, 0.4)
    cond = torch.stack([f.cond for f in frames])
    tfs = torch.stack([f.tfs for f in frames])
    terms = TrainStep(avatar, BodyPriors(anny_body), config.train)(batch, cond, tfs, 10)
    texture = set(avatar.color_net.parameters()) | set(avatar.color_grid.parameters())
    others = [p for p in avatar.parameters() if p not in texture and p.requires_grad]
    grads = torch.autograd.grad(terms["rgb"], others + list(texture), allow_unused=True,
                                retain_graph=True)  # fmt: skip
    moved = [g for g in grads[: len(others)] if g is not None and g.abs().max() > 0]
    assert not moved, f"{len(moved)} non-texture parameters get colour gradients"
    assert all(g is not None for g in grads[len(others):])
    assert sum(float(g.abs().sum()) for g in grads[len(others):]) > 0
    shape = list(avatar.shape_net.parameters())
    normal = torch.autograd.grad(terms["normal"], shape, allow_unused=True)
    assert any(g is not None and g.abs().max() > 0 for g in normal)
    rgb, target = torch.zeros(1, 2, 3), torch.tensor([[[0.3, 0.6, 0.0], [1.0, 1.0, 1.0]]])
    assert color_loss(rgb, target, torch.tensor([[True, False]])) == pytest.approx(0.3)
