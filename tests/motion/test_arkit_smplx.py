"""ARKit face curves onto SMPL-X: the least-squares map through Anny's facial actions, its cache
and the import / animate paths (synthetic SMPL-X model of tests/conftest.py)."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from xavatar.body import create_body_model
from xavatar.body.smplx_synthetic import synthetic_smplx_arrays, write_synthetic_smplx
from xavatar.cli import main
from xavatar.motion import arkit_smplx
from xavatar.motion.arkit import write_arkit_csv
from xavatar.motion.arkit_smplx import (
    align_heads,
    anny_face_actions,
    closest_surface_points,
    face_map_key,
    fit_face_map,
    load_face_map,
    smplx_face,
    smplx_face_map,
    transfer_displacements,
)
from xavatar.motion.importer import motion_params


@pytest.fixture(scope="module")
def face(anny_body, smplx_body, tmp_path_factory):
    """Anny's actions, the fitted map of the synthetic SMPL-X model and the cache holding it.
    (anny_body is built before XAVATAR_CACHE_DIR moves, so Anny's own cache is not rebuilt.)"""
    cache = tmp_path_factory.mktemp("face_cache")
    anny_face = anny_face_actions(anny_body)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("XAVATAR_CACHE_DIR", str(cache))
        face_map = smplx_face_map(smplx_body, anny_face=anny_face)
    return SimpleNamespace(cache=cache, anny=anny_face, map=face_map,
                           labels=anny_face.labels)  # fmt: skip


def _csv(path, labels, values):
    write_arkit_csv(path, labels, np.asarray(values, dtype=float), fps=30.0)
    return path


def _posed(body, params):
    with torch.no_grad():
        return body(params).vertices


def test_closest_surface_points_transfer_affine_fields_exactly():
    # barycentric lookup on the nearest surface point reproduces any affine field on the mesh
    import trimesh

    mesh = trimesh.creation.icosphere(2)
    rng = np.random.default_rng(0)
    points = rng.normal(size=(200, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    points *= rng.uniform(0.9, 1.1, (200, 1))
    tri, bary, dist = closest_surface_points(points, mesh.vertices, mesh.faces)
    a, b = rng.normal(size=(3, 3)), rng.normal(size=3)
    field = mesh.vertices @ a.T + b
    closest = np.einsum("nc,ncx->nx", bary, mesh.vertices[mesh.faces[tri]])
    got = np.einsum("nc,ncx->nx", bary, field[mesh.faces[tri]])
    np.testing.assert_allclose(got, closest @ a.T + b, atol=1e-9)
    brute = np.linalg.norm(points[:, None] - mesh.vertices[None], axis=-1).min(1)
    assert np.all(dist <= brute + 1e-9)  # never farther than the nearest vertex


def test_fitted_expression_reproduces_the_transferred_displacement(face, smplx_body, tmp_path):
    # (1) a model whose expression basis holds the transferred fields of 10 actions: the fit
    # must find them one-hot with a residual near 0 (checks transfer, basis, solve, indexing)
    fm, sface = face.map, smplx_face(smplx_body)
    scale, offset = align_heads(face.anny.eye_centres, sface.eye_joints)
    disp, _ = transfer_displacements(face.anny, sface.rest, scale, offset)
    order = [
        k
        for k in np.argsort(-fm.displacement_mm)
        if fm.targets[k] == "expression" and not face.labels[k].startswith("jaw")
    ][:10]
    arrays = synthetic_smplx_arrays(0)
    arrays["shapedirs"][:, :, 10:] = 0.0
    for i, k in enumerate(order):
        arrays["shapedirs"][sface.index, :, 10 + i] = disp[k]
    np.savez(tmp_path / "SMPLX_NEUTRAL.npz", **arrays)
    body = create_body_model("smplx", tmp_path)
    exact = fit_face_map(body, anny_face=face.anny, jaw_actions=())
    for i, k in enumerate(order):
        assert exact.residual[k] < 1e-2, (face.labels[k], exact.residual[k])  # measured ≤ 0.003
        np.testing.assert_allclose(exact.expression[:, k], np.eye(10)[i], atol=0.02)  # ridge
    # (2) the real synthetic basis: the model-checked residual is the least-squares optimum
    fitted = [k for k, t in enumerate(fm.targets) if t == "expression"]
    assert len(fitted) >= 30
    for k in fitted:
        d = disp[k].reshape(-1)
        best, *_ = np.linalg.lstsq(sface.basis, d, rcond=None)
        optimum = np.linalg.norm(sface.basis @ best - d) / np.linalg.norm(d)
        assert optimum - 1e-3 < fm.residual[k] < min(optimum + 0.02, 1.0)  # ridge, float32
    # a jaw rotation explains jawOpen better than the 10 random synthetic directions can
    k = face.labels.index("jawOpen")
    assert fm.targets[k] == "jaw+expression"
    assert fm.residual[k] < fm.expression_residual[k] - 0.1  # measured 0.59 vs 0.78
    for side in ("Left", "Right"):  # eyeLook* turns the eyeballs (both models look along +Z)
        e = fm.eyes[:, face.labels.index(f"eyeLookDown{side}")]
        rot = e[:3] if side == "Left" else e[3:]
        assert np.degrees(rot[0]) > 5 and abs(rot[1]) < 0.02  # about +X: gaze goes down


def test_jaw_open_curve_opens_the_smplx_mouth(face, smplx_body, tmp_path, monkeypatch):
    monkeypatch.setenv("XAVATAR_CACHE_DIR", str(face.cache))
    csv = _csv(tmp_path / "jaw.csv", ["jawOpen"], np.ones((3, 1)))
    params, report = motion_params(csv, smplx_body, 30.0)
    assert report["face"]["smplx"]["from_cache"] is True
    assert report["face"]["smplx"]["actions"]["jawOpen"]["to"] == "jaw+expression"
    assert len(report["face"]["actions_missing"]) == 51
    assert float(params.jaw_pose[0, 0]) > 0.2  # opening: about +X (measured 0.38 rad)
    rest = smplx_body.zero_params(1)
    moved = _posed(smplx_body, params[:1])[0] - _posed(smplx_body, rest)[0]
    top = smplx_body.skinning_weights.argmax(-1)
    jaw = torch.nonzero(top == smplx_body.bone_names.index("jaw"))[:, 0]
    z = smplx_body.canonical_vertices[jaw, 2]
    lower_lip = jaw[z >= z.quantile(0.8)]  # the front of the jaw
    drop_mm = -float(moved[lower_lip, 1].mean()) * 1000
    assert drop_mm > 5.0, drop_mm  # measured 19 mm


def test_zero_curves_give_zero_face_and_the_map_is_linear(face, smplx_body, tmp_path, monkeypatch):
    monkeypatch.setenv("XAVATAR_CACHE_DIR", str(face.cache))
    zero, _ = motion_params(_csv(tmp_path / "z.csv", face.labels, np.zeros((4, 52))), smplx_body)
    for key in ("expression", "jaw_pose", "eye_pose"):
        assert float(getattr(zero, key).abs().max()) == 0.0
    rng = np.random.default_rng(1)
    c = rng.uniform(0, 1, (5, 52))
    e1, j1, y1 = face.map.apply(c)
    e2, j2, y2 = face.map.apply(0.5 * c)
    np.testing.assert_allclose(e2, 0.5 * e1, atol=1e-12)
    np.testing.assert_allclose(j2, 0.5 * j1, atol=1e-12)
    np.testing.assert_allclose(y2, 0.5 * y1, atol=1e-12)


def test_face_map_cache_is_reused_and_keyed_by_content(face, smplx_body, smplx_dir, tmp_path,
                                                       monkeypatch):  # fmt: skip
    monkeypatch.setenv("XAVATAR_CACHE_DIR", str(face.cache))
    files = sorted(face.cache.glob("arkit-smplx-*.npz"))
    assert len(files) == 1 and files[0].name == f"{face_map_key(smplx_body.model_file)}.npz"
    stamp = files[0].stat().st_mtime_ns

    def no_fit(*args, **kwargs):
        raise AssertionError("the cached map should have been used")

    monkeypatch.setattr(arkit_smplx, "fit_face_map", no_fit)
    again = smplx_face_map(smplx_body)
    assert again.from_cache and files[0].stat().st_mtime_ns == stamp
    np.testing.assert_array_equal(again.expression, face.map.expression)
    np.testing.assert_array_equal(again.jaw, face.map.jaw)
    assert again.targets == face.map.targets
    assert not [p for p in face.cache.iterdir() if p.suffix == ".tmp"]  # atomic, nothing left
    with np.load(files[0], allow_pickle=False) as f:  # plain arrays only
        assert f["expression"].shape == (10, 52)
    # the same content elsewhere has the same key; another model file another key
    copy = tmp_path / "copy" / "SMPLX_NEUTRAL.npz"
    copy.parent.mkdir()
    copy.write_bytes((smplx_dir / "SMPLX_NEUTRAL.npz").read_bytes())
    assert face_map_key(copy) == face_map_key(smplx_body.model_file)
    other = write_synthetic_smplx(tmp_path / "other", seed=1)
    assert face_map_key(other) != face_map_key(smplx_body.model_file)
    # a damaged cache file is not trusted
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not an npz")
    assert load_face_map(bad, 10) is None


def test_cli_imports_a_face_csv_onto_smplx(face, smplx_body, smplx_dir, tmp_path, monkeypatch):
    from xavatar.animate.animator import load_motion
    from xavatar.data.xhumans import SMPLX_KEYS, read_params_pkl

    monkeypatch.setenv("XAVATAR_CACHE_DIR", str(face.cache))
    values = np.zeros((6, 52))
    values[:, face.labels.index("jawOpen")] = np.linspace(0, 1, 6)
    values[:, face.labels.index("mouthSmileLeft")] = 0.7
    values[:, face.labels.index("eyeLookUpRight")] = 1.0
    csv = _csv(tmp_path / "face.csv", face.labels, values)
    take = tmp_path / "take"
    assert main(["motion", "import", str(csv), "--out", str(take), "--body", "smplx",
                 "--body-model-dir", str(smplx_dir)]) == 0  # fmt: skip
    pkls = sorted((take / "SMPLX").glob("mesh-f*_smplx.pkl"))
    assert len(pkls) == 6 and len(list((take / "SMPLX").glob("*.ply"))) == 6
    want_expr, want_jaw, want_eyes = face.map.apply(values)
    last = read_params_pkl(pkls[-1], SMPLX_KEYS)
    np.testing.assert_allclose(last["expression"], want_expr[-1], atol=1e-5)
    np.testing.assert_allclose(last["jaw_pose"], want_jaw[-1], atol=1e-6)
    np.testing.assert_allclose(last["reye_pose"], want_eyes[-1, 3:], atol=1e-6)
    assert np.degrees(np.linalg.norm(last["reye_pose"])) > 5
    first = read_params_pkl(pkls[0], SMPLX_KEYS)
    assert np.abs(first["jaw_pose"]).max() < 1e-7  # jawOpen 0 in the first frame
    report = json.loads((take / "import_report.json").read_text())
    smplx = report["face"]["smplx"]
    assert set(smplx["actions"]) == set(face.labels) and smplx["mean_residual"] < 1.0
    assert all(smplx["actions"][n]["to"] == "rest" for n in smplx["left_at_rest"])
    # animate --motion FACE.csv on an SMPL-X body: the same code path, the same values
    _, params = load_motion(csv, smplx_body)
    np.testing.assert_allclose(params.jaw_pose[-1].numpy(), want_jaw[-1], atol=1e-6)
    np.testing.assert_allclose(params.expression[-1].numpy(), want_expr[-1], atol=1e-5)
