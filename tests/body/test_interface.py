"""Interface tests that every backend must pass (parametrised over Anny and SMPL-X)."""

import copy
import math
from dataclasses import replace

import pytest
import torch

from tests.conftest import random_params
from xavatar.body import BONE_GROUP_NAMES, PartLabel, lbs
from xavatar.errors import BodyModelError


@pytest.fixture(params=["anny", "smplx"])
def body(request):
    return request.getfixturevalue(f"{request.param}_body")


def test_rest_space_lbs_reproduces_backend_vertices(body):
    """LBS of the backend's rest-space vertices with the returned rest transforms is exactly
    the backend's own output, for random poses of body, fingers, jaw and eyes + expression."""
    params = random_params(body, batch_size=3, scale=0.4)
    out = body(params)
    rebuilt = lbs.linear_blend_skinning(
        out.rest_vertices, body.skinning_weights, out.rest_transforms
    )
    err = (rebuilt - out.vertices).norm(dim=-1)
    assert err.max() <= 1e-4, f"max LBS error {err.max():.2e} m"


def test_bone_transforms_are_relative_to_canonical(body):
    params = random_params(body, batch_size=2, expression=False)
    out = body(params)
    # B maps each bone's canonical frame onto its posed frame: canonical joints land on posed joints
    moved = lbs.apply_transform(out.bone_transforms, body.canonical_joints[None, :, None]).squeeze(
        -2
    )
    assert torch.allclose(moved, out.joints, atol=1e-5)
    cano = body(body.canonical_params(1))
    eye = torch.eye(4).expand_as(cano.bone_transforms)
    assert torch.allclose(cano.bone_transforms, eye, atol=1e-5)
    assert torch.allclose(cano.vertices[0], body.canonical_vertices, atol=1e-6)


def test_canonical_lbs_exact_where_lbs_is_invertible(body):
    """Forward LBS of the canonical vertices with B reproduces the posed vertices exactly for
    every vertex whose bones all move rigidly together between rest and canonical pose; the
    remaining (hip/jaw blend) vertices differ only by LBS non-invertibility, bounded here."""
    params = random_params(body, batch_size=2, scale=0.3, expression=False)
    out = body(params)
    rebuilt = lbs.linear_blend_skinning(
        body.canonical_vertices, body.skinning_weights, out.bone_transforms
    )
    err = (rebuilt - out.vertices).norm(dim=-1)
    cano = body.canonical_rest_transforms  # (J, 4, 4)
    w = body.skinning_weights
    # A vertex is "rigid" when all bones with weight share the canonical transform of its top bone.
    top = cano[w.argmax(-1)]  # (V, 4, 4)
    same = ((cano[None] - top[:, None]).abs().amax((-1, -2)) < 1e-6) | (w < 1e-6)  # (V, J)
    rigid = same.all(-1)
    if body.name == "smplx":
        # pose correctives make every vertex differ; check exactness on a corrective-free copy
        assert err.mean() < 0.01
        body = copy.deepcopy(body)
        body._smplx.posedirs.zero_()
        body.float()  # refreshes the canonical buffers without correctives
        out = body(params)
        rebuilt = lbs.linear_blend_skinning(body.canonical_vertices, w, out.bone_transforms)
        err = (rebuilt - out.vertices).norm(dim=-1)
    assert rigid.float().mean() > 0.6
    assert err[:, rigid].max() <= 1e-4, f"rigid-vertex error {err[:, rigid].max():.2e} m"
    assert err.mean() < 1e-3, f"mean canonical LBS error {err.mean():.2e} m"


def test_canonical_star_pose_geometry(body):
    names = body.bone_names
    j = body.canonical_joints
    if body.name == "anny":
        hips = ("upperleg01.L", "upperleg01.R")
        knees = ("lowerleg01.L", "lowerleg01.R")
    else:
        hips, knees = ("left_hip", "right_hip"), ("left_knee", "right_knee")
    for hip, knee, sign in ((hips[0], knees[0], 1), (hips[1], knees[1], -1)):
        d = j[names.index(knee)] - j[names.index(hip)]
        angle = math.degrees(math.acos(float(-d[1] / d.norm())))
        assert 27 <= angle <= 33, f"{hip}: leg {angle:.1f}° from vertical"
        assert d[0] * sign > 0, "legs must spread outward (+X is the subject's left)"
    # jaw slightly open: jaw-skinned vertices sit lower and further back than in the rest pose
    p = body.canonical_params(1)
    assert p.jaw_pose[0].tolist() == pytest.approx([0.2, 0.0, 0.0])
    assert p.expression.abs().max() == 0
    jaw = names.index("jaw")
    chin = body.skinning_weights[:, jaw] > 0.9
    rest = body(body.zero_params(1)).vertices[0]
    offset = rest[:, 1] - body.canonical_vertices[:, 1]  # the legs move the pelvis, not the head
    drop = offset[chin] - offset[body.skinning_weights[:, names.index("head")] > 0.99].mean()
    assert drop.mean() > 0.003, f"the canonical chin is only {drop.mean() * 1000:.1f} mm lower"


def test_frame_is_y_up_z_forward(body):
    names = body.bone_names
    j = body.canonical_joints
    head = j[names.index("head")]
    pelvis = j[0]
    eye = j[names.index("eye.L" if body.name == "anny" else "left_eye_smplhf")]
    left_wrist = j[names.index("wrist.L" if body.name == "anny" else "left_wrist")]
    assert head[1] > pelvis[1] + 0.3
    assert eye[2] > head[2] + 0.02, "the face looks along +Z"
    assert left_wrist[0] > 0.2, "+X is the subject's left"


def test_global_orient_rotates_about_root_joint(body):
    p = body.zero_params(1)
    p.global_orient[0] = torch.tensor([0.0, math.pi / 2, 0.0])  # turn left, face +X
    p.transl[0] = torch.tensor([0.1, 0.2, 0.3])
    out = body(p)
    rest_root = body(body.zero_params(1)).joints[0, 0]
    assert torch.allclose(out.joints[0, 0], rest_root + p.transl[0], atol=1e-5)
    names = body.bone_names
    head = out.joints[0, names.index("head")]
    eye = out.joints[0, names.index("eye.L" if body.name == "anny" else "left_eye_smplhf")]
    assert eye[0] > head[0] + 0.02


def test_part_labels_one_per_vertex_and_in_place(body):
    labels = body.part_labels
    assert labels.shape == (body.num_vertices,)
    assert set(labels.unique().tolist()) == {int(p) for p in PartLabel}
    v = body.canonical_vertices
    names = body.bone_names
    j = body.canonical_joints
    left = j[names.index("wrist.L" if body.name == "anny" else "left_wrist")]
    right = j[names.index("wrist.R" if body.name == "anny" else "right_wrist")]
    lh, rh = v[labels == PartLabel.LEFT_HAND], v[labels == PartLabel.RIGHT_HAND]
    assert ((lh - left).norm(dim=-1) < (lh - right).norm(dim=-1)).all()
    assert ((rh - right).norm(dim=-1) < (rh - left).norm(dim=-1)).all()
    assert (lh - left).norm(dim=-1).max() < 0.25
    head = j[names.index("head")]
    face = v[labels == PartLabel.FACE]
    assert (face[:, 2] > head[2] - 0.02).float().mean() > 0.95, "face vertices are in front"
    assert (face - head).norm(dim=-1).max() < 0.2
    eyes_mouth = v[labels == PartLabel.EYES_MOUTH]
    assert (eyes_mouth - head).norm(dim=-1).max() < 0.2


def test_bone_groups(body):
    sizes = {g: len(body.bone_groups[g]) for g in BONE_GROUP_NAMES}
    if body.name == "smplx":
        assert sizes == {"face": 3, "left_hand": 16, "right_hand": 16, "body": 9, "full": 45}
    else:
        assert sizes == {"face": 5, "left_hand": 20, "right_hand": 20, "body": 9, "full": 53}
    w = body.skinning_weights
    for label, group, need in (
        (PartLabel.LEFT_HAND, "left_hand", 0.98),
        (PartLabel.RIGHT_HAND, "right_hand", 0.98),
    ):
        mass = w[body.part_labels == label].sum(0)
        assert mass[body.bone_groups[group]].sum() / mass.sum() >= need
    if body.name == "anny":  # the face group is chosen from the skinning mass (parts.py)
        face = (body.part_labels == PartLabel.FACE) | (body.part_labels == PartLabel.EYES_MOUTH)
        mass = w[face].sum(0)
        assert mass[body.bone_groups["face"]].sum() / mass.sum() >= 0.995


def test_condition_vector(body):
    p = random_params(body, batch_size=2)
    c = body.condition(p)
    assert c.shape == (2, body.condition_dim)
    assert torch.allclose(c[:, : 3 * body.n_body], p.body_pose / math.pi)
    assert torch.allclose(c[:, 3 * body.n_body :], p.expression)


def test_gradients_match_finite_differences(body):
    """d(random projection of posed vertices)/d(params): autograd vs central differences,
    in float64 on a private copy of the model, for body, finger, jaw, expression and shape."""
    body64 = copy.deepcopy(body).double()
    params = random_params(body64, batch_size=1, scale=0.3, seed=3).to(dtype=torch.float64)
    # Anny blends phenotypes piecewise-linearly with anchors at 0, 1/3, 1/2, 2/3, 1: stay off them.
    params.shape = (
        body64.subject_shape.clone() * 0 + 0.41
        if body.name == "anny"
        else body64.subject_shape + 0.3
    )
    g = torch.Generator().manual_seed(5)
    probe = torch.randn(body64.num_vertices, 3, generator=g, dtype=torch.float64)

    def objective(p):
        out = body64(p, validate=False)
        return (out.vertices[0] * probe).sum() + out.bone_transforms[0, :, :3, 3].sum()

    checks = [
        ("body_pose", 3),
        ("left_hand_pose", 4),
        ("jaw_pose", 0),
        ("expression", 1),
        ("shape", 2),
    ]
    for key, index in checks:
        leaf = getattr(params, key).clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(objective(replace(params, **{key: leaf})), leaf)
        eps = 1e-6
        plus, minus = leaf.detach().clone(), leaf.detach().clone()
        plus[0, index] += eps
        minus[0, index] -= eps
        fd = (
            objective(replace(params, **{key: plus})) - objective(replace(params, **{key: minus}))
        ) / (2 * eps)
        assert grad[0, index] != 0, f"{key}: no gradient flows"
        assert abs(grad[0, index] - fd) <= 1e-5 * abs(fd) + 1e-7, f"{key}: {grad[0, index]} vs {fd}"


def test_dtype_mismatch_is_a_clear_error(body):
    p = body.zero_params(1).to(dtype=torch.float64)
    with pytest.raises(BodyModelError, match="use params.to"):
        body(p)


def test_float64_copy_keeps_exact_canonical(body):
    body64 = copy.deepcopy(body).double()
    out = body64(body64.canonical_params(1))
    eye = torch.eye(4, dtype=torch.float64).expand_as(out.bone_transforms)
    assert (out.bone_transforms - eye).abs().max() < 1e-8


def test_bad_params_give_clear_errors(body):
    p = body.zero_params(2)
    p.body_pose[0, 1] = float("nan")
    with pytest.raises(BodyModelError, match="body_pose contains 1 NaN"):
        body(p)
    p = body.zero_params(2)
    p.left_hand_pose = torch.zeros(2, 7)
    with pytest.raises(BodyModelError, match=r"left_hand_pose must have shape \(2, "):
        body(p)
    p = body.zero_params(1)
    p.shape = torch.zeros(1, body.n_shape + 1)
    with pytest.raises(BodyModelError):
        body(p)


@pytest.mark.parametrize(
    "field, index, value, message",
    [
        ("expression", (1, 3), 100.0, r"expression has 100 \(frame 1, index 3\), outside"),
        ("body_pose", (0, 7), 1e4, r"body_pose rotates by 1e\+04 rad \(frame 0, joint 2\)"),
        ("global_orient", (1, 0), -13.0, r"global_orient rotates by 13 rad \(frame 1\); at most"),
        ("left_hand_pose", (0, 4), 20.0, "left_hand_pose rotates by 20 rad"),
        ("jaw_pose", (0, 0), 50.0, "jaw_pose rotates by 50 rad"),
        ("transl", (1, 2), 1500.0, r"transl has 1500 .*\[-100, 100\] m"),
    ],
)
def test_absurd_params_are_refused_naming_the_range(body, field, index, value, message):
    p = body.zero_params(2)
    getattr(p, field)[index] = value
    with pytest.raises(BodyModelError, match=message) as info:
        body(p)
    assert "\n" not in str(info.value) and body.name in str(info.value)


def test_plausible_params_pass_the_magnitude_checks(body):
    p = random_params(body, batch_size=4, scale=1.0)
    p.body_pose[:, :3] = torch.tensor([2 * math.pi - 0.01, 0.0, 0.0])  # a full turn: allowed
    p.transl[:] = torch.tensor([20.0, -3.0, 40.0])  # a large capture volume
    low, high = body.expression_range
    assert low <= 0 and high >= 1 and (body.name == "anny" or high >= 5)
    p.expression[0] = high
    assert torch.isfinite(body(p).vertices).all()


def test_expression_ranges_follow_the_backend(body):
    low, high = body.expression_range
    p = body.zero_params(1)
    p.expression[0, 0] = high + 0.5
    with pytest.raises(BodyModelError, match=rf"allowed range \[{low:g}, {high:g}\]"):
        body(p)
    if body.name == "smplx":
        p = body.zero_params(1)
        p.shape = torch.zeros(1, body.n_shape)
        p.shape[0, 2] = 30.0
        with pytest.raises(BodyModelError, match=r"shape has 30 .*betas"):
            body(p)
