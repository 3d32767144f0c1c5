import pytest
import torch

from tests.conftest import random_params
from xavatar.body import create_body_model, lbs
from xavatar.body.anny_backend import ANNY_TO_XAVATAR, _model_file
from xavatar.errors import BodyModelError


def test_anny_model_is_cached_as_compact_float32(anny_body):
    path = _model_file()
    assert path.exists() and path.stat().st_size < 80e6
    assert anny_body.skinning_weights.dtype == torch.float32
    assert anny_body.num_bones == 105 and "jaw" in anny_body.bone_names
    assert anny_body.parents[anny_body.bone_names.index("jaw")] == anny_body.bone_names.index(
        "head"
    )
    assert anny_body.n_expression == 52 and anny_body.n_shape == 6


def test_frame_conversion_is_a_proper_rotation():
    c = ANNY_TO_XAVATAR
    assert torch.allclose(c @ c.T, torch.eye(3)) and torch.det(c) == pytest.approx(1.0)
    assert c @ torch.tensor([0.0, 0.0, 1.0]) == pytest.approx(torch.tensor([0.0, 1.0, 0.0]))
    assert c @ torch.tensor([0.0, -1.0, 0.0]) == pytest.approx(torch.tensor([0.0, 0.0, 1.0]))


def test_jaw_bone_opens_the_mouth(anny_body):
    names = anny_body.bone_names
    p = anny_body.zero_params(2)
    p.jaw_pose[1, 0] = 0.3
    out = anny_body(p)
    moved = (out.vertices[1] - out.vertices[0]).norm(dim=-1)
    jaw_weight = anny_body.skinning_weights[:, names.index("jaw")]
    assert moved[jaw_weight > 0.9].mean() > 0.005  # chin moves by more than 5 mm
    chin = jaw_weight > 0.9
    assert (out.vertices[1, chin, 1] < out.vertices[0, chin, 1]).float().mean() > 0.9  # moves down


def test_expression_moves_only_the_head(anny_body):
    p = anny_body.zero_params(2)
    p.expression[1, anny_body.expression_labels.index("mouthSmileLeft")] = 1.0
    out = anny_body(p)
    moved = (out.vertices[1] - out.vertices[0]).norm(dim=-1)
    head_y = anny_body.canonical_joints[anny_body.bone_names.index("neck01")][1]
    assert moved.max() > 0.003
    assert (out.vertices[0, moved > 1e-5, 1] > head_y).all()


def test_finger_rotation_bends_only_that_finger(anny_body):
    names = anny_body.bone_names
    p = anny_body.zero_params(2)
    k = anny_body.left_hand_bones.index(names.index("finger2-1.L"))  # index finger, first joint
    p.left_hand_pose[1, 3 * k : 3 * k + 3] = torch.tensor([0.0, 0.0, 1.0])
    out = anny_body(p)
    moved = (out.vertices[1] - out.vertices[0]).norm(dim=-1) > 1e-4
    index_bones = [names.index(f"finger2-{i}.L") for i in (1, 2, 3)]
    carried = anny_body.skinning_weights[:, index_bones].sum(-1) > 1e-3
    assert moved.any() and (moved <= carried).all()


def test_canonical_vs_rest_lbs_consistency_statistics(anny_body):
    """The numbers quoted in docs/body-models.md: canonical-space LBS error for random poses."""
    p = random_params(anny_body, batch_size=4, scale=0.3, expression=False)
    out = anny_body(p)
    rebuilt = lbs.linear_blend_skinning(
        anny_body.canonical_vertices, anny_body.skinning_weights, out.bone_transforms
    )
    err = (rebuilt - out.vertices).norm(dim=-1)
    assert err.median() < 1e-5
    assert err.quantile(0.99) < 0.01


def test_phenotype_validation(anny_body):
    with pytest.raises(BodyModelError, match=r"in \[0, 1\]"):
        create_body_model("anny", shape=torch.tensor([0.5, 0.5, 0.5, 0.5, 1.5, 0.5]))
    with pytest.raises(BodyModelError, match="6 values"):
        create_body_model("anny", shape=torch.tensor([0.5, 0.5]))
    with pytest.raises(BodyModelError, match="only used with the smplx"):
        create_body_model("anny", body_model_dir="/tmp")
    with pytest.raises(BodyModelError, match="unknown body model"):
        create_body_model("smpl")


def test_phenotype_changes_height(anny_body):
    tall = create_body_model("anny", shape=torch.tensor([0.5, 0.5, 0.5, 0.5, 0.9, 0.5]))
    h0 = anny_body.canonical_vertices[:, 1].max() - anny_body.canonical_vertices[:, 1].min()
    h1 = tall.canonical_vertices[:, 1].max() - tall.canonical_vertices[:, 1].min()
    assert h1 > h0 + 0.05
