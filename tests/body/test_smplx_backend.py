import math
import pickle

import numpy as np
import pytest
import torch

from xavatar.body import PartLabel, create_body_model
from xavatar.body.smplx_synthetic import N_FACES, N_JOINTS, N_VERTICES, synthetic_smplx_arrays
from xavatar.errors import BodyModelError


def test_synthetic_model_has_smplx_sizes(smplx_body):
    assert smplx_body.num_vertices == N_VERTICES == 10475
    assert smplx_body.faces.shape == (N_FACES, 3)
    assert smplx_body.num_bones == N_JOINTS == 55
    assert smplx_body.param_shapes["body_pose"] == (63,)
    assert smplx_body.param_shapes["left_hand_pose"] == (45,)
    assert smplx_body.condition_dim == 73  # θ_b (63) + ψ (10), as X-Avatar


def test_canonical_hips_rotated_by_pi_over_6(smplx_body):
    rest = smplx_body(smplx_body.zero_params(1)).joints[0]
    cano = smplx_body.canonical_joints
    for hip, knee in ((1, 4), (2, 5)):
        a, b = rest[knee] - rest[hip], cano[knee] - cano[hip]
        angle = math.degrees(math.acos(float((a @ b) / (a.norm() * b.norm()))))
        assert angle == pytest.approx(30.0, abs=0.01)


def test_canonical_hands_are_flat(smplx_body):
    """With flat_hand_mean=False the canonical hand pose is −mean: the finger joints end up with
    identity rotations relative to their parents."""
    out = smplx_body.canonical()
    rel = out.rest_transforms[0]
    for j in range(25, 55):
        p = smplx_body.parents[j]
        local = torch.linalg.inv(rel[p]) @ rel[j]
        assert torch.allclose(local[:3, :3], torch.eye(3), atol=1e-5)


def test_groups_are_the_official_sets(smplx_body):
    g = {k: v.tolist() for k, v in smplx_body.bone_groups.items()}
    assert g["face"] == [12, 15, 22]
    assert g["left_hand"] == [20, *range(25, 40)]
    assert g["right_hand"] == [21, *range(40, 55)]
    assert g["body"] == [0, 1, 2, 4, 5, 16, 17, 18, 19]
    assert len(g["full"]) == 45 and 12 not in g["full"] and 15 in g["full"]


def test_label_file_is_used_when_present(tmp_path):
    arrays = synthetic_smplx_arrays()
    np.savez(tmp_path / "SMPLX_FEMALE.npz", **arrays)
    labels = {"body": list(range(0, 100)), "face": [100, 101], "left_hand": [200],
              "right_hand": [300, 301, 302], "eyes_mouth": [400]}  # fmt: skip
    with open(tmp_path / "non_watertight_female_vertex_labels.pkl", "wb") as f:
        pickle.dump(labels, f)
    body = create_body_model("smplx", tmp_path, gender="female")
    counts = torch.bincount(body.part_labels, minlength=5).tolist()
    assert counts == [N_VERTICES - 7, 2, 1, 3, 1]
    assert body.part_labels[301] == PartLabel.RIGHT_HAND


def test_model_file_found_in_smplx_subfolder(tmp_path):
    (tmp_path / "smplx").mkdir()
    np.savez(tmp_path / "smplx" / "SMPLX_MALE.npz", **synthetic_smplx_arrays())
    body = create_body_model("smplx", tmp_path, gender="male")
    assert body.model_file.parent.name == "smplx"


@pytest.mark.parametrize(
    "break_it, message",
    [
        (lambda a: a.pop("posedirs"), "missing 'posedirs'"),
        (
            lambda a: a.update(J_regressor=a["J_regressor"][:24]),
            r"J_regressor has shape \(24, 10475\)",
        ),
        (lambda a: a.update(weights=a["weights"][:100]), "weights has 100 vertices"),
        (lambda a: a["v_template"].__setitem__((0, 0), np.nan), "NaN"),
        (lambda a: a["posedirs"].__setitem__((5, 0, 0), np.inf), "NaN/inf values in posedirs"),
        (lambda a: a.update(v_template=a["v_template"].astype(str)), "not numeric"),
        (lambda a: a["f"].__setitem__((0, 0), 10**6), "faces must be integer vertex indices"),
        (lambda a: a["kintree_table"].__setitem__((0, 5), 7), "parent before its child"),
    ],
)
def test_invalid_model_files_are_rejected(tmp_path, break_it, message):
    arrays = synthetic_smplx_arrays()
    break_it(arrays)
    np.savez(tmp_path / "SMPLX_NEUTRAL.npz", **arrays)
    with pytest.raises(BodyModelError, match=message):
        create_body_model("smplx", tmp_path)


def test_missing_and_corrupt_model_files(tmp_path):
    with pytest.raises(BodyModelError, match="needs --body-model-dir"):
        create_body_model("smplx", None)
    with pytest.raises(BodyModelError, match="does not exist"):
        create_body_model("smplx", tmp_path / "nope")
    with pytest.raises(BodyModelError, match="expected SMPLX_NEUTRAL.npz"):
        create_body_model("smplx", tmp_path)
    (tmp_path / "SMPLX_NEUTRAL.npz").write_bytes(b"not a zip file at all")
    with pytest.raises(BodyModelError, match="not a readable SMPL-X model file"):
        create_body_model("smplx", tmp_path)
    with pytest.raises(BodyModelError, match="unknown SMPL-X gender"):
        create_body_model("smplx", tmp_path, gender="other")


def test_betas_change_the_body(smplx_dir):
    a = create_body_model("smplx", smplx_dir)
    b = create_body_model("smplx", smplx_dir, shape=torch.full((10,), 2.0))
    assert (a.canonical_vertices - b.canonical_vertices).norm(dim=-1).max() > 1e-3
    with pytest.raises(BodyModelError, match="betas"):
        create_body_model("smplx", smplx_dir, shape=torch.zeros(3))


def test_bad_label_files(tmp_path):
    np.savez(tmp_path / "SMPLX_NEUTRAL.npz", **synthetic_smplx_arrays())
    path = tmp_path / "non_watertight_neutral_vertex_labels.pkl"
    for bad, msg in (([1, 2], "dict"), ({"face": ["a"], "left_hand": [], "right_hand": [],
                      "eyes_mouth": []}, "integer vertex indices")):  # fmt: skip
        with open(path, "wb") as f:
            pickle.dump(bad, f)
        with pytest.raises(BodyModelError, match=msg):
            create_body_model("smplx", tmp_path)
    mask = np.zeros(N_VERTICES, bool)
    mask[[7, 8]] = True
    with open(path, "wb") as f:
        pickle.dump({"face": mask, "left_hand": [], "right_hand": [], "eyes_mouth": []}, f)
    body = create_body_model("smplx", tmp_path)
    assert (body.part_labels == PartLabel.FACE).nonzero().flatten().tolist() == [7, 8]
