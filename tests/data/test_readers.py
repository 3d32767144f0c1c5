import json
import pickle
import shutil

import numpy as np
import pytest
import torch

from xavatar.body.lbs import axis_angle_to_matrix
from xavatar.data.params import params_from_dicts, params_to_dicts, read_amass_npz, read_take_params
from xavatar.data.xhumans import (
    SMPLX_KEYS,
    ScanMesh,
    Subject,
    read_atlas_pkl,
    read_cameras,
    read_depth,
    read_params_pkl,
    read_scan_pkl,
    rgbd_point_cloud,
    write_atlas_pkl,
    write_depth,
    write_params_pkl,
    write_scan_pkl,
)
from xavatar.errors import DataError


@pytest.fixture
def subject_copy(tiny_subject, tmp_path):
    dst = tmp_path / "subject"
    shutil.copytree(tiny_subject, dst)
    return dst


def test_round_trips_preserve_every_field(tmp_path, anny_body):
    rng = np.random.default_rng(0)
    f32 = np.float32
    v, n = rng.normal(size=(50, 3)).astype(f32), rng.normal(size=(50, 3)).astype(f32)
    scan = ScanMesh(v, rng.integers(0, 50, (80, 3)), n, rng.random((50, 2)).astype(f32))
    write_scan_pkl(tmp_path / "m.pkl", scan)
    back = read_scan_pkl(tmp_path / "m.pkl")
    for k in ("vertices", "faces", "normals", "uvs"):
        assert np.array_equal(getattr(back, k), getattr(scan, k)), k
    atlas = rng.integers(0, 255, (16, 8, 3), dtype=np.uint8)
    write_atlas_pkl(tmp_path / "a.pkl", atlas)
    assert np.array_equal(read_atlas_pkl(tmp_path / "a.pkl"), atlas)
    depth = rng.random((12, 9)).astype(np.float32)
    write_depth(tmp_path / "d.tiff", depth)
    assert np.array_equal(read_depth(tmp_path / "d.tiff"), depth)
    smplx = {k: rng.normal(size=n).astype(np.float32) for k, n in SMPLX_KEYS.items()}
    write_params_pkl(tmp_path / "p.pkl", smplx)
    back = read_params_pkl(tmp_path / "p.pkl", SMPLX_KEYS)
    assert all(np.array_equal(back[k], smplx[k]) for k in SMPLX_KEYS)
    p = anny_body.zero_params(2)
    p.body_pose.normal_()
    p.expression.uniform_()
    dicts = params_to_dicts(p)
    again = params_from_dicts(dicts, anny_body)
    for k in (
        "global_orient",
        "transl",
        "body_pose",
        "left_hand_pose",
        "jaw_pose",
        "eye_pose",
        "expression",
    ):
        assert torch.equal(getattr(again, k), getattr(p, k)), k


def test_cameras_are_read_and_checked(subject_copy):
    take = Subject.open(subject_copy).takes["train"][0]
    k, ext = read_cameras(take.cameras_file)
    assert k.shape == (3, 3) and ext.shape == (len(take.frames), 4, 4)
    assert np.allclose(ext[:, :3, :3] @ ext[:, :3, :3].transpose(0, 2, 1), np.eye(3), atol=1e-9)
    np.savez(take.cameras_file, intrinsic=np.eye(2), extrinsic=ext)
    with pytest.raises(DataError, match=r"expected intrinsic \(3, 3\)"):
        read_cameras(take.cameras_file)


@pytest.mark.parametrize(
    "breakage, message",
    [
        (
            lambda s: shutil.rmtree(s / "train" / "Take1" / "ANNY"),
            "missing ANNY/ registration folder",
        ),
        (
            lambda s: (s / "train" / "Take1" / "ANNY" / "mesh-f00002_anny.pkl").unlink(),
            r"4 scans but 3 ANNY files \(frames without registration: \[2\]",
        ),
        (lambda s: (s / "body_model.json").unlink(), "no body model description"),
        (lambda s: (s / "body_model.json").write_text("{"), "not valid JSON"),
        (
            lambda s: (s / "body_model.json").write_text(
                json.dumps({"format": "xavatar-subject", "version": 9})
            ),
            "unsupported version 9",
        ),
        (lambda s: [shutil.rmtree(s / d) for d in ("train", "test")], "neither train/ nor test/"),
    ],
)
def test_subject_layout_errors(subject_copy, breakage, message):
    breakage(subject_copy)
    with pytest.raises(DataError, match=message):
        Subject.open(subject_copy)


def test_frame_file_errors(subject_copy, anny_body):
    take = Subject.open(subject_copy).takes["train"][0]
    p = take.params_file(1)
    data = pickle.loads(p.read_bytes())
    data["body_pose"][3] = np.nan
    p.write_bytes(pickle.dumps(data))
    with pytest.raises(DataError, match="body_pose contains NaN"):
        read_take_params(take, anny_body)
    data["body_pose"] = data["body_pose"][:10]
    p.write_bytes(pickle.dumps(data))
    with pytest.raises(DataError, match="body_pose has 10 values, expected 189"):
        read_take_params(take, anny_body)
    m = take.mesh_file(1)
    m.write_bytes(b"\x80\x04garbage")
    with pytest.raises(DataError, match="not a readable pickle"):
        read_scan_pkl(m)
    write_scan_pkl(m, ScanMesh(np.zeros((3, 3), np.float32), np.array([[0, 1, 5]])))
    with pytest.raises(DataError, match="face indices outside"):
        read_scan_pkl(m)
    m.write_bytes(pickle.dumps({"vertices": np.zeros((3, 2)), "faces": np.zeros((1, 3), int)}))
    with pytest.raises(DataError, match=r"vertices must have shape \(N, 3\)"):
        read_scan_pkl(m)
    write_atlas_pkl(take.atlas_file(1), np.zeros((4, 4, 3), np.uint8))
    take.atlas_file(1).write_bytes(pickle.dumps(np.zeros((4, 4), np.float32)))
    with pytest.raises(DataError, match="atlas must be"):
        read_atlas_pkl(take.atlas_file(1))


def test_amass_motion_is_converted_to_y_up(tmp_path, smplx_body):
    t = 3
    rng = np.random.default_rng(0)
    data = {
        "trans": rng.normal(size=(t, 3)), "root_orient": np.tile([np.pi / 2, 0, 0], (t, 1)),
        "pose_body": np.zeros((t, 63)), "pose_hand": np.tile(smplx_body.hands_mean.numpy(), (t, 1)),
        "pose_jaw": np.zeros((t, 3)), "pose_eye": np.zeros((t, 6)), "betas": np.zeros(16),
    }  # fmt: skip
    np.savez(tmp_path / "m.npz", **data)
    p = read_amass_npz(tmp_path / "m.npz", smplx_body)
    # a root rotated +90° about x in Z-up data is an unrotated body in Y-up
    assert torch.allclose(
        axis_angle_to_matrix(p.global_orient), torch.eye(3).expand(t, 3, 3), atol=1e-5
    )
    assert torch.allclose(p.left_hand_pose, torch.zeros(t, 45), atol=1e-6)  # absolute → relative
    out = smplx_body(p)
    # the whole body moved rigidly: pelvis = R_x(−90°)(rest pelvis + trans)
    rx = axis_angle_to_matrix(torch.tensor([-np.pi / 2, 0, 0]).float())
    rest_pelvis = smplx_body(smplx_body.zero_params(1)).joints[0, 0]
    want = (rest_pelvis + torch.from_numpy(data["trans"]).float()) @ rx.T
    assert torch.allclose(out.joints[:, 0], want, atol=1e-5)
    del data["pose_body"]
    np.savez(tmp_path / "bad.npz", **data)
    with pytest.raises(DataError, match="missing 'pose_body'"):
        read_amass_npz(tmp_path / "bad.npz", smplx_body)


def test_smplx_layout_subject(tmp_path, smplx_body):
    """A subject in the real X-Humans SMPL-X layout loads and its parameters pose the body."""
    root = tmp_path / "00099"
    take = root / "train" / "Take1"
    (take / "meshes_pkl").mkdir(parents=True)
    (take / "SMPLX").mkdir()
    np.save(root / "mean_shape_smplx.npy", np.zeros(10, np.float32))
    (root / "gender.txt").write_text("female\n")
    rng = np.random.default_rng(1)
    frames = [11, 12]
    written = []
    for f in frames:
        d = {k: (rng.normal(size=n) * 0.2).astype(np.float32) for k, n in SMPLX_KEYS.items()}
        written.append(d)
        write_params_pkl(take / "SMPLX" / f"mesh-f{f:05d}_smplx.pkl", d)
        p = params_from_dicts([d], smplx_body)
        v = smplx_body(p).vertices[0].detach().numpy()
        write_scan_pkl(
            take / "meshes_pkl" / f"mesh-f{f:05d}.pkl", ScanMesh(v, smplx_body.faces.numpy())
        )
    s = Subject.open(root)
    assert s.body_model == "smplx" and s.gender == "female"
    t = s.takes["train"][0]
    assert t.frames == frames and t.params_file(11).name == "mesh-f00011_smplx.pkl"
    params = read_take_params(t, smplx_body)
    assert torch.allclose(params.eye_pose[1, :3], torch.from_numpy(written[1]["leye_pose"]))
    assert torch.allclose(params.left_hand_pose[0], torch.from_numpy(written[0]["left_hand_pose"]))
    posed = smplx_body(params).vertices.detach().numpy()
    assert np.abs(posed[1] - read_scan_pkl(t.mesh_file(12)).vertices).max() < 1e-5
    with pytest.raises(DataError, match="need the anny body model"):
        from xavatar.data.params import ANNY_FIELDS

        params_from_dicts([{k: np.zeros(3) for k in ANNY_FIELDS}], smplx_body)


def test_face_indices_must_be_whole_numbers(tmp_path):
    v = np.zeros((4, 3), np.float32)
    m = tmp_path / "m.pkl"
    m.write_bytes(pickle.dumps({"vertices": v, "faces": np.array([[0, 1, 2], [1, 2, 3.0]])}))
    assert read_scan_pkl(m).faces.dtype == np.int64  # whole numbers stored as floats: fine
    for faces, message in (
        (np.array([[0, 1, 2], [1, 2.5, 3]]), "faces must be integer vertex indices, got 2.5"),
        (np.array([[0, 1, 2], [1, 2, 4]]), r"face indices outside 0\.\.3 \(e\.g\. 4\)"),
        (np.array([[0, -1, 2]]), r"face indices outside 0\.\.3 \(e\.g\. -1\)"),
        (np.array([[True, False, True]]), "faces must be integer vertex indices, got dtype bool"),
        (np.array([["0", "1", "2"]]), "faces must be integer vertex indices, got dtype <U1"),
        (np.array([[0, 1, np.nan]]), "faces contains NaN"),
        (np.array([[0, 1, 1e30]]), "face indices too large"),
    ):
        m.write_bytes(pickle.dumps({"vertices": v, "faces": faces}))
        with pytest.raises(DataError, match=message):
            read_scan_pkl(m)


def test_missing_atlases_are_an_error_naming_the_file(subject_copy):
    atlas = subject_copy / "train" / "Take2" / "meshes_pkl" / "atlas-f00003.pkl"
    atlas.unlink()
    with pytest.raises(DataError, match=r"missing file .*Take2/meshes_pkl/atlas-f00003\.pkl"):
        Subject.open(subject_copy)
    for p in (subject_copy / "train" / "Take2" / "meshes_pkl").glob("atlas-*.pkl"):
        p.unlink()  # a whole take without atlases, while the others have them
    with pytest.raises(DataError, match="4 of the 4 scans of train/Take2 have no atlas"):
        Subject.open(subject_copy)
    for p in subject_copy.rglob("atlas-*.pkl"):
        p.unlink()  # none at all, but the scans have uvs: the atlases were deleted
    with pytest.raises(DataError, match="texture coordinates .* no texture atlas at all"):
        Subject.open(subject_copy)


def test_a_subject_without_any_texture_is_accepted_with_a_warning(subject_copy, caplog):
    for p in subject_copy.rglob("atlas-*.pkl"):
        p.unlink()
    for p in subject_copy.rglob("mesh-f*.pkl"):
        if p.parent.name == "meshes_pkl":
            data = pickle.loads(p.read_bytes())
            del data["uvs"]
            p.write_bytes(pickle.dumps(data))
    s = Subject.open(subject_copy)
    assert "no texture atlases" in caplog.text and "grey" in caplog.text
    take = s.takes["train"][0]
    assert take.scan_colors(1, read_scan_pkl(take.mesh_file(1))) is None


def test_absurd_registration_values_name_the_file(subject_copy, anny_body):
    take = Subject.open(subject_copy).takes["train"][0]
    p = take.params_file(3)
    data = pickle.loads(p.read_bytes())
    data["expression"][7] = 100.0
    p.write_bytes(pickle.dumps(data))
    with pytest.raises(DataError, match=r"mesh-f00003_anny\.pkl: anny expression has 100"):
        read_take_params(take, anny_body)


def test_uint16_millimetre_depth_is_read_as_metres(subject_copy, tmp_path, monkeypatch):
    import tifffile
    from scipy.spatial import cKDTree

    mm = np.array([[0, 1, 999], [1000, 2500, 65535]], np.uint16)
    tifffile.imwrite(tmp_path / "mm.tiff", mm)
    depth = read_depth(tmp_path / "mm.tiff")
    assert depth.dtype == np.float32
    assert np.allclose(depth, [[0, 0.001, 0.999], [1.0, 2.5, 65.535]], rtol=1e-7, atol=0)
    tifffile.imwrite(tmp_path / "u8.tiff", np.ones((2, 2), np.uint8))
    with pytest.raises(DataError, match="float metres or uint16 millimetres, got dtype uint8"):
        read_depth(tmp_path / "u8.tiff")
    # a frame stored as a depth camera would (uint16 mm) gives the same cloud within 1 mm
    monkeypatch.setenv("XAVATAR_CACHE_DIR", str(tmp_path / "cache"))
    take = Subject.open(subject_copy).takes["train"][0]
    metres, *_ = rgbd_point_cloud(take, 2)
    path = take.depth_image(2)
    original = read_depth(path)
    tifffile.imwrite(path, np.round(original * 1000).astype(np.uint16))
    assert np.abs(read_depth(path) - original).max() <= 0.5e-3 + 1e-6
    millimetres, *_ = rgbd_point_cloud(take, 2)
    # the 5 cm depth-jump test may keep or drop a pixel more at an occlusion boundary
    assert len(millimetres) == pytest.approx(len(metres), rel=0.01)
    assert np.percentile(cKDTree(metres).query(millimetres)[0], 99) < 1e-3


def _cameras_for(take, count):
    """Rewrite the take's cameras.npz with ``count`` extrinsics (its own, cut or repeated)."""
    k, ext = read_cameras(take.cameras_file)
    np.savez(take.cameras_file, intrinsic=k, extrinsic=np.resize(ext, (count, 4, 4)))


def _fill_depth(take, value):
    path = take.depth_image(2)
    write_depth(path, np.full(read_depth(path).shape, value, np.float32))


@pytest.mark.parametrize(
    "breakage, message",
    [
        (
            lambda t: t.depth_image(2).unlink(),
            r"missing file \S*train/Take1/render/depth/depth_000002\.tiff \(the depth image of "
            r"frame 2 of train/Take1\)",
        ),
        (
            lambda t: t.color_image(2).unlink(),
            r"missing file \S*render/image/color_000002\.png \(the colour image of frame 2",
        ),
        (lambda t: t.cameras_file.unlink(), r"missing file \S*render/cameras\.npz \(the cameras"),
        (lambda t: _cameras_for(t, 3), r"cameras\.npz: 3 extrinsics but train/Take1 has 4 frames"),
        (lambda t: _cameras_for(t, 6), r"cameras\.npz: 6 extrinsics but train/Take1 has 4 frames"),
    ]
    + [
        (
            lambda t, v=value: _fill_depth(t, v),
            r"depth_000002\.tiff: all depth values are invalid \(0, NaN, inf or > 10 m\)",
        )
        for value in (0.0, np.nan, np.inf, 1500.0)  # 1500: millimetres stored as float
    ],
)
def test_rgbd_input_errors_name_the_file(subject_copy, tmp_path, monkeypatch, breakage, message):
    monkeypatch.setenv("XAVATAR_CACHE_DIR", str(tmp_path / "cache"))
    take = Subject.open(subject_copy).takes["train"][0]
    breakage(take)
    with pytest.raises(DataError, match=message):
        rgbd_point_cloud(take, 2)
