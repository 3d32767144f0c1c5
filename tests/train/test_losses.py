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
