import json

import numpy as np
import pytest
import trimesh

from tests.conftest import small_config
from xavatar.animate.animator import animate
from xavatar.cli import main
from xavatar.data.xhumans import Subject, colored_scan, read_scan_pkl
from xavatar.errors import DataError
from xavatar.eval.evaluate import evaluate
from xavatar.methods import get_method


@pytest.fixture(scope="module")
def tiny_run(tiny_subject, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    get_method("xavatar").fit(tiny_subject, out, small_config(train__steps=3), force=True)
    return out


def _edge_face_counts(faces: np.ndarray) -> np.ndarray:
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
    return np.unique(e, axis=0, return_counts=True)[1]


def test_animate_writes_closed_meshes_near_the_ground_truth(tiny_run, tiny_subject, tmp_path):
    """Closed surfaces, except where the skinned surface ran into another part and was cut
    away (the union; model/meshing.py): a short open seam along the intersection."""
    take = Subject.open(tiny_subject).takes["test"][0]
    s = animate(tiny_run, take.path, tmp_path / "anim", resolution=64, render=True)
    assert s["frames"] == len(take.frames) and s["seconds_per_frame"] > 0
    for k, frame in enumerate(take.frames):
        mesh = trimesh.load(tmp_path / "anim" / f"{k:04d}_def.ply", process=False)
        counts = _edge_face_counts(np.asarray(mesh.faces))
        assert counts.max() == 2 and (counts == 1).mean() < 0.02  # manifold, seams at most
        assert mesh.visual.vertex_colors.shape[0] == len(mesh.vertices)
        scan = read_scan_pkl(take.mesh_file(frame))
        gt = trimesh.Trimesh(scan.vertices, scan.faces, process=False)
        _, d, _ = trimesh.proximity.closest_point(gt, mesh.vertices[::20])
        assert np.median(d) < 0.03  # a barely trained avatar is the body: within clothes' reach
        assert (tmp_path / "anim" / f"{k:04d}.png").exists()
    with pytest.raises(Exception, match="--force"):
        animate(tiny_run, take.path, tmp_path / "anim", resolution=32)


def test_evaluate_ground_truth_against_itself_and_mismatched_frames(tiny_subject, tmp_path):
    subject = Subject.open(tiny_subject)
    pred = tmp_path / "pred"
    for take in subject.takes["test"]:
        (pred / take.name).mkdir(parents=True)
        for k, f in enumerate(take.frames):  # the scans with their atlas baked into vertices
            colored_scan(take, f).export(pred / take.name / f"{k:04d}_def.ply")
    r = evaluate(pred, tiny_subject, "test", tmp_path / "m.json", samples=2000, image_size=256)
    assert r["frames"] == sum(len(t.frames) for t in subject.takes["test"])
    assert r["mean"]["all/cd"] < 0.5 and r["mean"]["hands/cd"] < 0.5 and r["mean"]["face/nc"] > 0.95
    # the texture renders compare like with like (the scan's UV seams kept apart): vertex
    # colours vs the atlas differ only between vertices
    assert r["mean"]["all/psnr"] > 20 and r["mean"]["all/ssim"] > 0.8, r["mean"]
    assert r["mean"]["face/psnr"] > 20 and r["mean"]["hands/psnr_overlap"] > 20
    assert json.loads((tmp_path / "m.json").read_text())["frames"] == r["frames"]
    assert np.load(tmp_path / "m.npz")["all_cd"].shape == (r["frames"],)
    (pred / subject.takes["test"][0].name / "0000_def.ply").unlink()
    with pytest.raises(DataError, match="frame lists must match"):
        evaluate(pred, tiny_subject, "test", samples=500)
    assert main(["evaluate", "--pred", str(pred), "--gt", str(tiny_subject)]) == 2
    assert main(["evaluate", "--pred", str(pred), "--gt", str(tiny_subject), "--views",
                 "-1"]) == 2  # fmt: skip
