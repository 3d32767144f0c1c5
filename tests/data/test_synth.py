import json

import numpy as np
import pytest
import torch
import trimesh

from xavatar.body import PartLabel, create_body_model
from xavatar.body.lbs import axis_angle_to_matrix, matrix_to_axis_angle
from xavatar.data.params import read_take_params
from xavatar.data.synth.config import SynthConfig
from xavatar.data.synth.subject import synthesize_subject
from xavatar.data.xhumans import (
    Subject,
    colored_scan,
    colored_scan_cache,
    point_cloud_cache,
    read_atlas_pkl,
    read_scan_pkl,
    rgbd_point_cloud,
)
from xavatar.errors import XAvatarError


def test_subject_loads_through_readers(tiny_subject, anny_body, tmp_path, monkeypatch):
    monkeypatch.setenv("XAVATAR_CACHE_DIR", str(tmp_path))
    s = Subject.open(tiny_subject)
    assert s.body_model == "anny" and s.shape.shape == (6,)
    assert [t.name for t in s.takes["train"]] == ["Take1", "Take2"]
    assert [len(t.frames) for t in s.takes["test"]] == [3, 3]
    take = s.takes["train"][0]
    params = read_take_params(take, anny_body)
    assert params.batch_size == 4
    scan = read_scan_pkl(take.mesh_file(1))
    atlas = read_atlas_pkl(take.atlas_file(1))
    assert atlas.shape == (128, 128, 3) and scan.uvs is not None
    merged = trimesh.Trimesh(scan.vertices, scan.faces)  # merges UV-seam duplicates
    assert merged.is_watertight
    mesh = colored_scan(take, 1)
    assert colored_scan_cache(take, 1).is_relative_to(tmp_path)  # cached outside the dataset
    assert colored_scan_cache(take, 1).exists() and not take.colored_ply(1).exists()
    assert mesh.visual.vertex_colors.shape[0] == len(scan.vertices)


def test_clothing_is_not_the_body_and_deforms_with_pose(tiny_subject, anny_body):
    s = Subject.open(tiny_subject)
    take = s.takes["train"][1]  # squat: knees and hips flex over the take
    params = read_take_params(take, anny_body)
    body = anny_body(params).vertices.detach().numpy()
    index = np.load(tiny_subject / "scan_to_body.npy")
    offsets = []
    for i, f in enumerate(take.frames):
        scan = read_scan_pkl(take.mesh_file(f))
        offsets.append(np.linalg.norm(scan.vertices - body[i][index], axis=1))
    offsets = np.stack(offsets)
    labels = anny_body.part_labels.numpy()[index]
    torso = labels == PartLabel.BODY
    assert np.median(offsets[:, torso]) > 0.005  # clothes, shoes and hair stand off the body
    assert np.percentile(offsets[:, torso], 90) > 0.015
    hands = labels == PartLabel.LEFT_HAND
    assert np.median(offsets[:, hands]) < 1e-4  # hands are bare skin
    change = offsets.max(0) - offsets.min(0)  # over the squat cycle
    assert change[torso].max() > 0.004  # pose-dependent folds / hem, not a rigid offset


def test_depth_backprojection_lies_on_the_scan(tiny_subject, tmp_path, monkeypatch):
    monkeypatch.setenv("XAVATAR_CACHE_DIR", str(tmp_path))
    take = Subject.open(tiny_subject).takes["train"][0]
    points, colors, normals = rgbd_point_cloud(take, 2)
    scan = read_scan_pkl(take.mesh_file(2))
    mesh = trimesh.Trimesh(scan.vertices, scan.faces, process=False)
    pick = np.random.default_rng(0).choice(len(points), min(2000, len(points)), replace=False)
    _, dist, _ = trimesh.proximity.closest_point(mesh, points[pick])
    assert len(points) > 1000
    assert np.percentile(dist, 95) <= 2e-3
    cache = point_cloud_cache(take, 2)
    assert cache.is_relative_to(tmp_path) and cache.exists()  # cached outside the dataset
    again = rgbd_point_cloud(take, 2)
    assert np.allclose(again[0], points, atol=1e-6) and (again[1] == colors).all()


def test_minimal_mode_registration_reproduces_scan_exactly(minimal_subject, anny_body):
    s = Subject.open(minimal_subject)
    body = create_body_model("anny", shape=torch.as_tensor(s.shape))
    index = np.load(minimal_subject / "scan_to_body.npy")
    for take in s.takes["train"] + s.takes["test"]:
        posed = body(read_take_params(take, body)).vertices.detach().numpy()
        for i, f in enumerate(take.frames):
            scan = read_scan_pkl(take.mesh_file(f))
            assert np.abs(scan.vertices - posed[i][index]).max() < 1e-5


def test_train_and_test_poses_are_disjoint_and_expressive(tiny_subject, anny_body):
    s = Subject.open(tiny_subject)

    def stacked(split):
        ps = [read_take_params(t, anny_body) for t in s.takes[split]]
        keys = ("body_pose", "left_hand_pose", "right_hand_pose", "jaw_pose", "expression")
        return {k: torch.cat([getattr(p, k) for p in ps]) for k in keys}

    train, test = stacked("train"), stacked("test")
    full_train = torch.cat(list(train.values()), 1)
    full_test = torch.cat(list(test.values()), 1)
    assert torch.cdist(full_test, full_train).min() > 0.3  # no test frame repeats a train pose
    for key in ("left_hand_pose", "right_hand_pose", "expression", "jaw_pose"):
        assert train[key].std(0).max() > 0.05, f"{key} does not vary over the train takes"
    meta = json.loads((tiny_subject / "synth.json").read_text())
    train_moves = {t["body"] for t in meta["takes"] if t["split"] == "train"}
    test_moves = {t["body"] for t in meta["takes"] if t["split"] == "test"}
    assert not train_moves & test_moves
    train_gestures = {g for t in meta["takes"] if t["split"] == "train" for g in t["gestures"]}
    test_gestures = {g for t in meta["takes"] if t["split"] == "test" for g in t["gestures"]}
    assert not train_gestures & test_gestures


def test_synth_is_deterministic(tmp_path, anny_body):
    cfg = SynthConfig(train_takes=1, test_takes=1, frames=2, test_frames=2, atlas_size=32, seed=7)
    a, b = tmp_path / "a", tmp_path / "b"
    synthesize_subject(a, cfg)
    synthesize_subject(b, cfg)
    for f in sorted(a.rglob("*.pkl")):
        assert f.read_bytes() == (b / f.relative_to(a)).read_bytes(), f
    other = tmp_path / "c"
    synthesize_subject(other, SynthConfig(**{**cfg.__dict__, "seed": 8}))
    pa = read_scan_pkl(a / "train/Take1/meshes_pkl/mesh-f00001.pkl")
    pc = read_scan_pkl(other / "train/Take1/meshes_pkl/mesh-f00001.pkl")
    assert np.abs(pa.vertices - pc.vertices).max() > 1e-4


def test_noise_and_holes_options(tmp_path, anny_body):
    cfg = SynthConfig(train_takes=1, test_takes=1, frames=2, test_frames=2, atlas_size=32,
                      minimal=True, noise_mm=2.0, holes=3)  # fmt: skip
    synthesize_subject(tmp_path / "n", cfg)
    scan = read_scan_pkl(tmp_path / "n/train/Take1/meshes_pkl/mesh-f00001.pkl")
    assert not trimesh.Trimesh(scan.vertices, scan.faces).is_watertight


def test_pose_noise_perturbs_the_registration_only(tmp_path, anny_body):
    """--pose-noise-deg D: the rotation between each true and noisy body / finger / jaw joint
    has per-axis std D (root, eyes, translation untouched), --expression-noise S adds std S to
    the facial actions; the scans are byte-identical to the noise-free subject of the same seed
    and true_params/ holds exactly that subject's registration."""
    from xavatar.cli import main
    from xavatar.data.params import anny_sizes, params_from_dicts
    from xavatar.data.synth.noise import NOISY_ROTATIONS
    from xavatar.data.xhumans import read_params_pkl

    common = ["--minimal", "--train-takes", "2", "--test-takes", "1", "--frames", "4",
              "--test-frames", "2", "--atlas-size", "32", "--seed", "5"]  # fmt: skip
    clean, noisy = tmp_path / "clean", tmp_path / "noisy"
    assert main(["synth", "--out", str(clean), *common]) == 0
    assert main(["synth", "--out", str(noisy), *common, "--pose-noise-deg", "2",
                 "--expression-noise", "0.05"]) == 0  # fmt: skip
    for f in sorted(clean.rglob("meshes_pkl/*.pkl")):
        assert f.read_bytes() == (noisy / f.relative_to(clean)).read_bytes(), f
    assert not (clean / "train/Take1/true_params").exists()
    s = Subject.open(noisy)
    body = create_body_model("anny", shape=torch.as_tensor(s.shape))
    sizes = anny_sizes(body)
    rel, expr = [], []
    for take in s.takes["train"] + s.takes["test"]:
        reg = read_take_params(take, body)
        for f in take.frames:  # true_params/ = the clean subject's ANNY/, byte for byte
            name = take.params_file(f).name
            clean_file = clean / take.split / take.name / "ANNY" / name
            assert (take.path / "true_params" / name).read_bytes() == clean_file.read_bytes()
        files = [take.path / "true_params" / take.params_file(f).name for f in take.frames]
        true = params_from_dicts([read_params_pkl(f, sizes) for f in files], body)
        for k in ("global_orient", "transl", "eye_pose"):
            assert torch.equal(getattr(reg, k), getattr(true, k)), k
        for k in NOISY_ROTATIONS:
            r_noisy = axis_angle_to_matrix(getattr(reg, k).view(-1, 3).double())
            r_true = axis_angle_to_matrix(getattr(true, k).view(-1, 3).double())
            rel.append(matrix_to_axis_angle(r_noisy @ r_true.mT))
        expr.append(reg.expression - true.expression)
        # the registration mesh is the body posed with the noisy parameters
        ply = trimesh.load(take.registration_ply(take.frames[0]), process=False)
        posed = body(reg[0]).vertices[0].detach().numpy()
        assert np.abs(np.asarray(ply.vertices) - posed).max() < 1e-5
    rel = torch.cat(rel)  # (frames × 102 joints, 3)
    assert rel.shape[0] == 10 * (63 + 2 * 19 + 1)
    assert float(rel.std().rad2deg()) == pytest.approx(2.0, rel=0.06)
    assert float(rel.mean().rad2deg()) == pytest.approx(0.0, abs=0.1)
    assert float(torch.cat(expr).std()) == pytest.approx(0.05, rel=0.1)


def test_synth_refuses_non_empty_folder_and_bad_options(tmp_path):
    (tmp_path / "mine.txt").write_text("keep")
    with pytest.raises(XAvatarError, match="not empty"):
        synthesize_subject(tmp_path, SynthConfig())
    assert (tmp_path / "mine.txt").read_text() == "keep"
    with pytest.raises(XAvatarError, match="train-takes"):
        synthesize_subject(tmp_path / "x", SynthConfig(train_takes=9))
    with pytest.raises(XAvatarError, match="phenotype"):
        synthesize_subject(tmp_path / "y", SynthConfig(phenotype=(2, 0, 0, 0, 0, 0)))
    with pytest.raises(XAvatarError, match="pose-noise-deg"):
        synthesize_subject(tmp_path / "z", SynthConfig(pose_noise_deg=-1))


def test_synth_force_replaces_the_earlier_subject_whole(tmp_path, anny_body):
    """--force over an earlier subject: its extra frames and takes go, user files stay."""
    out = tmp_path / "s"
    small = dict(test_takes=1, atlas_size=32, minimal=True)
    synthesize_subject(out, SynthConfig(train_takes=2, frames=5, test_frames=5, **small))
    (out / "notes.txt").write_text("keep")
    (out / "train" / "README.txt").write_text("keep")
    synthesize_subject(out, SynthConfig(train_takes=1, frames=3, test_frames=3, **small),
                       force=True)  # fmt: skip
    s = Subject.open(out)
    assert [t.name for t in s.takes["train"]] == ["Take1"] and not (out / "train/Take2").exists()
    assert [t.frames for t in s.takes["train"] + s.takes["test"]] == [[1, 2, 3], [1, 2, 3]]
    for take in ("train/Take1", "test/Take1"):
        for sub, pattern in (("meshes_pkl", "mesh-f*.pkl"), ("meshes_pkl", "atlas-f*.pkl"),
                             ("ANNY", "*.pkl"), ("ANNY", "*.ply")):  # fmt: skip
            assert len(list((out / take / sub).glob(pattern))) == 3, (take, pattern)
    assert json.loads((out / "synth.json").read_text())["config"]["frames"] == 3
    assert (out / "notes.txt").read_text() == "keep"
    assert (out / "train" / "README.txt").read_text() == "keep"


def test_synth_force_refuses_takes_it_did_not_write(tmp_path):
    out = tmp_path / "s"
    (out / "train" / "Take1" / "SMPLX").mkdir(parents=True)
    with pytest.raises(XAvatarError, match=r"Take1 was not written by xavatar synth"):
        synthesize_subject(out, SynthConfig(), force=True)
    assert (out / "train" / "Take1" / "SMPLX").is_dir()


def test_synth_fails_fast_on_an_unwritable_out(tmp_path, monkeypatch):
    """The folder is probed before the body model is even built."""
    import xavatar.data.synth.subject as subject

    monkeypatch.setattr(subject, "AnnyBody", lambda **kw: pytest.fail("built the body first"))
    (tmp_path / "file").write_text("x")
    with pytest.raises(XAvatarError, match="not a folder"):
        synthesize_subject(tmp_path / "file" / "s", SynthConfig())
    ro = tmp_path / "ro"
    ro.mkdir()

    def refuse(self, *args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(type(ro), "touch", refuse)
    with pytest.raises(XAvatarError, match="--out .* is not writable: Permission denied"):
        synthesize_subject(ro / "s", SynthConfig())


SKIRT_CFG = dict(train_takes=1, test_takes=1, frames=2, test_frames=2, atlas_size=128, seed=5)


@pytest.fixture(scope="module")
def skirt_subjects(tmp_path_factory, anny_body):
    """A tiny skirt subject (with RGB-D), a second run of it, and the same subject without."""
    root = tmp_path_factory.mktemp("skirt")
    cfg = SynthConfig(**SKIRT_CFG, skirt=True, rgbd=True, image_scale=0.2)
    synthesize_subject(root / "skirt", cfg)
    synthesize_subject(root / "again", cfg)
    synthesize_subject(root / "plain", SynthConfig(**SKIRT_CFG))
    return root / "skirt", root / "again", root / "plain"


def _all_frames(subject):
    s = Subject.open(subject)
    return [(t, f) for t in s.takes["train"] + s.takes["test"] for f in t.frames]


def test_skirt_scans_are_watertight_unions(skirt_subjects):
    skirt, _, plain = skirt_subjects
    assert not (skirt / "scan_to_body.npy").exists() and (plain / "scan_to_body.npy").exists()
    assert json.loads((skirt / "synth.json").read_text())["config"]["skirt"] is True
    for take, f in _all_frames(skirt):
        scan = read_scan_pkl(take.mesh_file(f))
        assert len(scan.vertices) == len(scan.uvs) == len(scan.normals)
        assert scan.faces.max() < len(scan.vertices)
        assert np.isfinite(scan.normals).all() and np.allclose(
            np.linalg.norm(scan.normals, axis=1), 1, atol=1e-3
        )
        merged = trimesh.Trimesh(scan.vertices, scan.faces)  # merges UV-seam duplicates
        assert merged.is_watertight and merged.volume > 0
        on_skirt = (scan.uvs[scan.faces][..., 1] > 0.9).all(1)  # the skirt's atlas strip
        assert on_skirt.sum() > 500
    plain_scan = read_scan_pkl(plain / "train/Take1/meshes_pkl/mesh-f00001.pkl")
    skirt_scan = read_scan_pkl(skirt / "train/Take1/meshes_pkl/mesh-f00001.pkl")
    assert len(skirt_scan.vertices) != len(plain_scan.vertices)  # not the body topology
    atlas = read_atlas_pkl(skirt / "train/Take1/meshes_pkl/atlas-f00001.pkl")
    plain_atlas = read_atlas_pkl(plain / "train/Take1/meshes_pkl/atlas-f00001.pkl")
    strip = atlas[: int(0.1 * len(atlas)), : int(0.9 * len(atlas))].reshape(-1, 3).astype(int)
    assert (strip[:, 0] > 2 * strip[:, 1]).all()  # dark red skirt fabric
    assert (atlas[13:] == plain_atlas[13:]).all()  # the body's texels are unchanged


def test_skirt_bridges_the_legs(skirt_subjects, anny_body):
    skirt, _, plain = skirt_subjects
    names = anny_body.bone_names
    hip = [names.index(f"upperleg01.{s}") for s in "LR"]
    knee = [names.index(f"lowerleg01.{s}") for s in "LR"]
    for take in Subject.open(skirt).takes["train"]:
        joints = anny_body(read_take_params(take, anny_body)).joints.detach().numpy()
        mid = 0.5 * (joints[:, hip] + joints[:, knee]).mean(1)  # between the mid-thighs
        for i, f in enumerate(take.frames):
            rel = take.mesh_file(f).relative_to(skirt)
            with_skirt, without = (read_scan_pkl(s / rel) for s in (skirt, plain))
            inside = [trimesh.Trimesh(m.vertices, m.faces).contains(mid[i][None])[0]
                      for m in (with_skirt, without)]  # fmt: skip
            assert inside == [True, False], (take.name, f)


def test_skirt_is_deterministic_and_renders(skirt_subjects, tmp_path, monkeypatch):
    monkeypatch.setenv("XAVATAR_CACHE_DIR", str(tmp_path))
    skirt, again, _ = skirt_subjects
    for take, f in _all_frames(skirt):
        rel = take.mesh_file(f).relative_to(skirt)
        assert (skirt / rel).read_bytes() == (again / rel).read_bytes(), rel
    take = Subject.open(skirt).takes["train"][0]
    points, colors, _ = rgbd_point_cloud(take, 1)
    scan = read_scan_pkl(take.mesh_file(1))
    mesh = trimesh.Trimesh(scan.vertices, scan.faces, process=False)
    _, dist, _ = trimesh.proximity.closest_point(mesh, points)
    assert len(points) > 500 and np.percentile(dist, 95) <= 2e-3
    c = colors.astype(int)
    assert ((c[:, 0] > 2 * c[:, 1]) & (c[:, 0] > 40)).sum() > 100  # the skirt is in view


def _all_takes(subject):
    s = Subject.open(subject)
    return s.takes["train"] + s.takes["test"]


def _orbit_center(take):
    """The point the RGB-D cameras orbit: the centre of the take's first registered body."""
    ply = trimesh.load(take.registration_ply(take.frames[0]), process=False)
    return np.asarray(ply.vertices).mean(0)


def test_rgbd_cameras_go_once_around_the_person(tiny_subject):
    from xavatar.data.xhumans import read_cameras
    from xavatar.render import Camera

    for take in _all_takes(tiny_subject):
        k, ext = read_cameras(take.cameras_file)
        n = len(take.frames)
        offset = np.stack([Camera(k, e, 1, 1).center for e in ext]) - _orbit_center(take)
        angles = np.degrees(np.arctan2(offset[:, 0], offset[:, 2])) % 360
        assert angles[0] == pytest.approx(90, abs=1e-3)  # frame 1: camera 25 of 100, as before
        assert np.all(np.diff(np.unwrap(np.radians(angles))) > 0)  # one direction
        gaps = np.diff(np.sort(angles), append=np.sort(angles)[0] + 360)
        # n views evenly round the circle (camera indices are rounded to the 3.6° grid)
        assert gaps.max() <= 360 / n + 3.61 and gaps.min() >= 360 / n - 3.61
        assert np.linalg.norm(offset[:, [0, 2]], axis=1) == pytest.approx(np.full(n, 6.0), abs=1e-4)


def _smoothstep_hole(theta_deg):
    t = np.clip((theta_deg - 60) / 20, 0, 1)
    return t * t * (3 - 2 * t)


def test_depth_noise_follows_the_documented_rule(tiny_subject, tmp_path):
    """--depth-noise-mm 3 on the same subject: only the depth TIFFs change; the depth error has
    std 3 mm · (z / z_ref)², and pixels seen edge-on become holes by the smoothstep rule."""
    from xavatar.data.xhumans import read_cameras, read_depth
    from xavatar.render import Camera, render_mesh

    meta = json.loads((tiny_subject / "synth.json").read_text())["config"]
    cfg = SynthConfig(**{**meta, "phenotype": tuple(meta["phenotype"]), "depth_noise_mm": 3.0})
    noisy = tmp_path / "noisy"
    synthesize_subject(noisy, cfg)
    for f in sorted(p for p in tiny_subject.rglob("*") if p.is_file()):
        rel = f.relative_to(tiny_subject)
        if rel.parent.name != "depth" and rel.name != "synth.json":
            assert f.read_bytes() == (noisy / rel).read_bytes(), rel  # scans, colour, masks...
    ratio, err, expected, lost, holes = [], [], [], 0, 0.0
    for take in _all_takes(tiny_subject):
        k, ext = read_cameras(take.cameras_file)
        center = _orbit_center(take)
        for i, f in enumerate(take.frames):
            clean = read_depth(take.depth_image(f))
            dirty = read_depth(noisy / take.depth_image(f).relative_to(tiny_subject))
            z_ref = ext[i, 2, :3] @ center + ext[i, 2, 3]
            both = (clean > 0) & (dirty > 0)
            sigma = 3e-3 * (clean[both] / z_ref) ** 2
            err.append(dirty[both] - clean[both])
            expected.append(sigma)
            ratio.append((dirty[both] - clean[both]) / sigma)
            scan = read_scan_pkl(take.mesh_file(f))
            scan_mesh = trimesh.Trimesh(scan.vertices, scan.faces, process=False)
            cam = Camera(k, ext[i], clean.shape[1], clean.shape[0])
            r = render_mesh(scan_mesh, cam)
            assert np.array_equal(r.depth, clean)  # the very render synth wrote
            rays = cam.pixel_rays()[1].reshape(r.normal.shape)
            cos = np.abs(np.einsum("hwi,hwi->hw", r.normal, rays))
            theta = np.degrees(np.arccos(np.clip(cos, 0, 1)))
            hole = (clean > 0) & (dirty == 0)
            assert theta[hole].min() > 60  # no holes on surfaces facing the camera
            assert hole[(clean > 0) & (theta >= 80)].all()  # edge-on: always a hole
            lost += hole.sum()
            holes += _smoothstep_hole(theta[clean > 0]).sum()
    err, expected, ratio = np.concatenate(err), np.concatenate(expected), np.concatenate(ratio)
    predicted = np.sqrt(np.mean(expected**2))
    print(f"depth noise std {err.std() * 1e3:.3f} mm (rule: {predicted * 1e3:.3f} mm), "
          f"{lost} holes (rule: {holes:.0f})")  # fmt: skip
    assert err.std() == pytest.approx(predicted, rel=0.2)
    assert ratio.std() == pytest.approx(1.0, rel=0.05) and abs(ratio.mean()) < 0.05
    assert lost > 100 and lost == pytest.approx(holes, rel=0.25)


def test_depth_noise_needs_rgbd(tmp_path):
    with pytest.raises(XAvatarError, match="--depth-noise-mm .* needs --rgbd"):
        synthesize_subject(tmp_path / "d", SynthConfig(depth_noise_mm=3))
    with pytest.raises(XAvatarError, match="--depth-noise-mm must be ≥ 0"):
        synthesize_subject(tmp_path / "e", SynthConfig(rgbd=True, depth_noise_mm=-1))
