"""Motion import / export: BVH parsing, rotation transfer, round trips, ARKit faces, CLI (the joint
fit: test_fit.py; the floor: test_floor.py)."""

import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from tests.conftest import random_params
from tests.motion.helpers import CMU, MIXAMO, skeleton_bvh, smooth_anny_motion, t_pose
from xavatar.cli import main
from xavatar.errors import DataError, XAvatarError
from xavatar.motion.bvh import read_bvh
from xavatar.motion.export import write_body_bvh, write_body_npz
from xavatar.motion.importer import import_motion, motion_params
from xavatar.motion.kinematics import forward_kinematics, forward_kinematics_reference, to_matrix
from xavatar.motion.retarget import finger_error_split
from xavatar.motion.skeletons import SMPLX_JOINTS

_UNMAPPED = ("LHipJoint", "RHipJoint", "LeftFingerBase", "RightFingerBase")


def _joints(body, params):
    with torch.no_grad():
        return body(params).joints


def _error_mm(body, got, ref, bones):
    idx = [body.bone_names.index(b) for b in bones]
    e = (got[:, idx] - ref[:, idx]).norm(dim=-1) * 1000
    finger = torch.tensor(["finger" in b for b in bones])
    return float(e[:, ~finger].max()), float(e[:, finger].max()) if finger.any() else 0.0


def test_bvh_reader_any_channel_order(tmp_path):
    text = """HIERARCHY
ROOT Hips
{
  OFFSET 1 2 3
  CHANNELS 6 Zposition Xposition Yposition Yrotation Xrotation Zrotation
  JOINT Chest
  {
    OFFSET 0 10 0
    CHANNELS 3 Xrotation Zrotation Yrotation
    End Site
    {
      OFFSET 0 5 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.1
1 2 3 10 20 30 40 50 60
0 0 0 0 0 0 0 0 90
"""
    (tmp_path / "a.bvh").write_text(text)
    bvh = read_bvh(tmp_path / "a.bvh")
    assert bvh.names == ["Hips", "Chest"] and bvh.parents == [-1, 0] and bvh.fps == 10
    rot, root, _ = bvh.local_rotations()
    np.testing.assert_allclose(root[0], [1 + 2, 2 + 3, 3 + 1])  # offset + (X, Y, Z) channels
    want = Rotation.from_euler("YXZ", [10, 20, 30], degrees=True).as_matrix()
    np.testing.assert_allclose(rot[0, 0], want, atol=1e-12)
    want = Rotation.from_euler("XZY", [40, 50, 60], degrees=True).as_matrix()
    np.testing.assert_allclose(rot[0, 1], want, atol=1e-12)
    glob, pos = forward_kinematics(torch.from_numpy(rot), torch.from_numpy(bvh.rest_positions()),
                                   bvh.parents, torch.from_numpy(root))  # fmt: skip
    # frame 1: Chest rotates about Y only; its head is 10 up from the hips at (1, 2, 3)
    np.testing.assert_allclose(pos[1, 1].numpy(), [1, 12, 3], atol=1e-12)


def test_fast_forward_kinematics_matches_the_reference(anny_body):
    gen = torch.Generator().manual_seed(0)
    rot = to_matrix(torch.randn(5, anny_body.num_bones, 3, generator=gen, dtype=torch.float64))
    rest = torch.randn(anny_body.num_bones, 3, generator=gen, dtype=torch.float64)
    root = torch.randn(5, 3, generator=gen, dtype=torch.float64)
    g, p = forward_kinematics(rot, rest, anny_body.parents, root)
    g_ref, p_ref = forward_kinematics_reference(rot.numpy(), rest.numpy(), anny_body.parents,
                                                root.numpy())  # fmt: skip
    np.testing.assert_allclose(g.numpy(), g_ref, atol=1e-12)
    np.testing.assert_allclose(p.numpy(), p_ref, atol=1e-12)


@pytest.mark.parametrize("fmt", ["bvh", "npz"])
def test_anny_round_trip_reproduces_joints(anny_body, tmp_path, fmt):
    body = anny_body
    params = random_params(body, 12, 0.3, expression=False)
    ref = _joints(body, params)
    path = tmp_path / f"m.{fmt}"
    (write_body_bvh if fmt == "bvh" else write_body_npz)(path, body, params, 30.0)
    got, report = motion_params(path, body, 30.0)
    assert report["family"] == "anny" and got.batch_size == 12
    body_mm, finger_mm = _error_mm(body, _joints(body, got), ref, body.bone_names)
    assert body_mm < 5.0 and finger_mm < 3.0  # measured ≈ 0.0005 mm


def test_smplx_round_trip_and_amass_reader(smplx_body, tmp_path):
    from xavatar.data.params import read_amass_npz

    body = smplx_body
    params = random_params(body, 6, 0.3, expression=False)
    ref = _joints(body, params)
    write_body_bvh(tmp_path / "m.bvh", body, params, 30.0)
    got, report = motion_params(tmp_path / "m.bvh", body, 30.0)
    assert report["family"] == "smplx"
    assert _error_mm(body, _joints(body, got), ref, body.bone_names)[0] < 5.0
    write_body_npz(tmp_path / "m.npz", body, params, 30.0)
    amass = read_amass_npz(tmp_path / "m.npz", body)  # the existing AMASS reader agrees
    assert float((_joints(body, amass) - ref).abs().max()) < 1e-4


@pytest.mark.parametrize("case", ["mixamo", "mixamo_tpose", "cmu_120fps", "turned", "z_up"])
def test_bvh_families_transfer_onto_anny(anny_body, tmp_path, case):
    body = anny_body
    table = CMU if case == "cmu_120fps" else MIXAMO
    fps = 120.0 if case == "cmu_120fps" else 30.0
    bones = [b for n, b, _ in table if n not in _UNMAPPED]
    params, glob = smooth_anny_motion(body, bones, 97 if fps == 120 else 25, fps)
    ref = _joints(body, params)
    world = None
    if case == "turned":  # the file's character faces +X
        world = Rotation.from_euler("y", 90, degrees=True).as_matrix()
    elif case == "z_up":
        world = Rotation.from_euler("x", 90, degrees=True).as_matrix()
    skeleton_bvh(tmp_path / "m.bvh", body, params, glob, table,
                 scale=100.0 if table is MIXAMO else 1 / 0.056,
                 order="XYZ" if table is MIXAMO else "ZXY", fps=fps,
                 rest_glob=t_pose(body) if case == "mixamo_tpose" else None, world=world,
                 prefix="mixamorig:" if case == "mixamo" else "")  # fmt: skip
    got, report = motion_params(tmp_path / "m.bvh", body, 30.0)
    assert report["family"] == ("cmu" if table is CMU else "mixamo")
    step = round(fps / 30)
    ref = ref[::step]
    assert got.batch_size == len(ref)
    joints = _joints(body, got)
    body_mm, finger_mm = _error_mm(body, joints, ref, bones)
    assert body_mm < 5.0 and finger_mm < 3.0, (body_mm, finger_mm)
    feet = [body.bone_names.index(f"foot.{s}") for s in "LR"]
    assert float((joints[:, feet, 1] - ref[:, feet, 1]).abs().max()) < 0.02  # on the floor
    assert any(n.endswith("LeftHandIndex1") for n in report["mapped"])
    assert "upperarm02.L" in report["target_bones_at_rest"]  # twist bones have no source


def test_bvh_onto_smplx_stands_and_faces_forward(smplx_body, anny_body, tmp_path):
    params, glob = smooth_anny_motion(anny_body, [b for _, b, _ in MIXAMO], 10, 30.0)
    skeleton_bvh(tmp_path / "m.bvh", anny_body, params, glob, MIXAMO)
    got, report = motion_params(tmp_path / "m.bvh", smplx_body, 30.0)
    body_mm, _ = finger_error_split(report)
    joints = _joints(smplx_body, got)
    src = report["source_positions"]
    names = list(SMPLX_JOINTS)
    order = read_bvh(tmp_path / "m.bvh").names
    for side, bvh in (("left", "LeftFoot"), ("right", "RightFoot")):
        k = order.index(bvh)
        height = joints[:, names.index(f"{side}_ankle"), 1] - src[:, k, 1].float()
        assert float(height.abs().max()) < 0.05  # the synthetic SMPL-X has other proportions
    # faces the same way: the hips' left-right axis of target and source agree
    lat_t = joints[:, names.index("left_hip")] - joints[:, names.index("right_hip")]
    il, ir = (order.index(x) for x in ("LeftUpLeg", "RightUpLeg"))
    lat_s = (src[:, il] - src[:, ir]).float()
    cos = torch.nn.functional.cosine_similarity(lat_t, lat_s, dim=-1)
    assert float(cos.min()) > 0.95
    assert body_mm < 60.0  # proportions differ; reported per joint


def test_amass_smplh_onto_anny_without_smplx_files(anny_body, tmp_path):
    body = anny_body
    t = 4
    poses = np.zeros((t, 156))
    trans = np.zeros((t, 3))
    trans[:, 1] = np.linspace(0, 1, t)  # Z-up file: walks along +Y = our −Z
    np.savez(tmp_path / "a.npz", poses=poses, trans=trans, mocap_framerate=30.0)
    got, report = motion_params(tmp_path / "a.npz", body, 30.0)
    joints = _joints(body, got)
    ua, la = (body.bone_names.index(f"{b}.L") for b in ("upperarm01", "lowerarm01"))
    arm = joints[0, la] - joints[0, ua]
    assert float(arm[0] / arm.norm()) > 0.95  # SMPL's T-pose: the arm points along +X
    assert float(joints[-1, 0, 2] - joints[0, 0, 2]) < -0.9  # root path kept
    assert any("approximate" in n for n in report["notes"])


def test_arkit_csv_drives_the_face(anny_body, tmp_path):
    from xavatar.motion.arkit import read_arkit_csv, write_arkit_csv

    labels = anny_body.expression_labels
    vals = np.random.default_rng(0).uniform(0, 1, (20, len(labels)))
    write_arkit_csv(tmp_path / "f.csv", labels[:30], vals[:, :30], fps=60.0)
    curves, fps, missing = read_arkit_csv(tmp_path / "f.csv", labels, fps=30.0)
    assert fps == 30.0 and missing == labels[30:]
    np.testing.assert_allclose(curves[:, :30], vals[::2, :30], atol=1e-5)
    params = random_params(anny_body, 10, 0.2, expression=False)
    write_body_bvh(tmp_path / "m.bvh", anny_body, params, 30.0)
    got, report = motion_params(tmp_path / "m.bvh", anny_body, 30.0, face=tmp_path / "f.csv")
    np.testing.assert_allclose(got.expression[:, :30].numpy(), vals[::2, :30], atol=1e-5)
    assert report["face"]["actions_missing"] == labels[30:]
    (tmp_path / "bad.csv").write_text("Timecode,Foo,Bar\n00:00:00:00.000,1,2\n")
    with pytest.raises(DataError, match="no ARKit blend-shape columns"):
        read_arkit_csv(tmp_path / "bad.csv", labels)


def test_cli_import_export_and_animate_loader(anny_body, tmp_path, capsys):
    from xavatar.animate.animator import load_motion

    params = random_params(anny_body, 5, 0.3, expression=False)
    write_body_bvh(tmp_path / "m.bvh", anny_body, params, 30.0)
    take = tmp_path / "take"
    assert main(["motion", "import", str(tmp_path / "m.bvh"), "--out", str(take)]) == 0
    assert len(list((take / "ANNY").glob("mesh-f*_anny.pkl"))) == 5
    assert len(list((take / "ANNY").glob("mesh-f*_anny.ply"))) == 5
    report = json.loads((take / "import_report.json").read_text())
    assert report["frames"] == 5 and report["family"] == "anny"
    names, loaded = load_motion(take, anny_body)
    assert float((_joints(anny_body, loaded) - _joints(anny_body, params)).abs().max()) < 1e-3
    _, direct = load_motion(tmp_path / "m.bvh", anny_body)  # on the fly, same code path
    assert float((direct.body_pose - loaded.body_pose).abs().max()) < 1e-5
    # no overwrite without --force; then export and import back
    capsys.readouterr()
    assert main(["motion", "import", str(tmp_path / "m.bvh"), "--out", str(take)]) == 2
    assert "--force" in capsys.readouterr().err
    for fmt in ("bvh", "npz"):
        out = tmp_path / f"back.{fmt}"
        assert main(["motion", "export", str(take), "--format", fmt, "--out", str(out)]) == 0
        again, _ = motion_params(out, anny_body, 30.0)
        assert float((_joints(anny_body, again) - _joints(anny_body, params)).abs().max()) < 5e-3
    assert main(["motion", "export", str(take), "--format", "bvh", "--out",
                 str(tmp_path / "back.bvh")]) == 2  # fmt: skip


def _bvh(tmp_path, frames="Frames: 1\nFrame Time: 0.0333\n0 0 0 0 0 0\n", root="Hips"):
    text = (f"HIERARCHY\nROOT {root}\n{{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition "
            f"Zposition Zrotation Xrotation Yrotation\n End Site\n {{\n  OFFSET 0 1 0\n }}\n}}\n"
            f"MOTION\n{frames}")  # fmt: skip
    path = tmp_path / "x.bvh"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda p: _bvh(p), "unknown skeleton: recognised Hips→pelvis"),
        (lambda p: _bvh(p, "Frames: 0\nFrame Time: 0.0333\n"), "no motion"),
        (lambda p: _bvh(p, "Frames: 1\nFrame Time: 0.0333\n0 0 nan 0 0 0\n"), "NaN"),
        (lambda p: _bvh(p, "Frames: 2\nFrame Time: 0.0333\n0 0 0 0 0 0\n"), "only 1 complete"),
        (lambda p: (p / "x.bvh").write_text("HIERARCHY\nROOT Hips\n{\n}\n") and p / "x.bvh",
         "no motion"),
        (lambda p: np.savez(p / "x.npz", poses=np.zeros((3, 156)), trans=np.zeros((2, 3)))
         or p / "x.npz", "trans has 2 frames, poses has 3"),
        (lambda p: np.savez(p / "x.npz", joints=np.zeros((3, 2, 3)), names=np.array(["a"]))
         or p / "x.npz", "1 names for 2 joints"),
        (lambda p: (p / "x.csv").write_text("A,B\n1,2\n") and p / "x.csv", "no ARKit"),
    ],
)  # fmt: skip
def test_bad_inputs_give_one_line_errors(anny_body, tmp_path, capsys, make, message):
    path = make(tmp_path)
    with pytest.raises(XAvatarError, match=message.replace("(", r"\(")):
        motion_params(path, anny_body, 30.0)
    out = tmp_path / "out"
    assert main(["motion", "import", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("xavatar: error:")
    assert not out.exists()  # nothing written on failure


def test_import_with_like_subject_and_nothing_outside_out(minimal_subject, tmp_path, anny_body):
    params = random_params(anny_body, 3, 0.2, expression=False)
    write_body_bvh(tmp_path / "m.bvh", anny_body, params, 30.0)
    before = {p for p in tmp_path.rglob("*")}
    report = import_motion(tmp_path / "m.bvh", tmp_path / "t", like=minimal_subject)
    assert report["body"]["like"] == str(minimal_subject)
    meta = json.loads((minimal_subject / "body_model.json").read_text())
    np.testing.assert_allclose(report["body"]["shape"], meta["shape"])
    new = {p for p in tmp_path.rglob("*")} - before
    assert all(p == tmp_path / "t" or (tmp_path / "t") in p.parents for p in new)


def test_batched_transfer_matches_the_reference_path(anny_body, tmp_path):
    from xavatar.motion.importer import bvh_source
    from xavatar.motion.retarget import retarget

    params, glob = smooth_anny_motion(anny_body, [b for _, b, _ in MIXAMO], 6, 30.0)
    skeleton_bvh(tmp_path / "m.bvh", anny_body, params, glob, MIXAMO, rest_glob=t_pose(anny_body))
    fast, _ = retarget(bvh_source(tmp_path / "m.bvh", None), anny_body)
    slow, _ = retarget(bvh_source(tmp_path / "m.bvh", None), anny_body, reference=True)
    diff = (_joints(anny_body, fast) - _joints(anny_body, slow)).abs().max()
    assert float(diff) < 1e-5
