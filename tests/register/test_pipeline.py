"""``xavatar register`` end to end on a synthetic subject with a projecting detector (known 3D
landmarks), then training on the result; and its one-line errors on bad input."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from tests.conftest import small_config
from xavatar.cli import main
from xavatar.data.params import read_take_params
from xavatar.data.subject_body import open_subject_body
from xavatar.data.xhumans import Subject, read_scan_pkl
from xavatar.errors import DataError, RegistrationError
from xavatar.fitting.landmarks import fit_regressor
from xavatar.register.config import RegisterConfig
from xavatar.register.detect import LANDMARKS, Detection2D, ProjectingDetector, scan_key
from xavatar.register.pipeline import Registrar, _load_scan, find_takes, register_subject

TINY = RegisterConfig(views=4, image_height=240, iterations=0.4, warm_iterations=0.5,
                      warm_detail_iterations=0.5, backward_iterations=0.5,
                      shape_frames=2, shape_rounds=2, surface_samples=1500,
                      surface_landmark_weight=1.0, face_landmark_weight=3.0,
                      recalibrate_frames=0)  # fmt: skip
# (the projecting detector's landmarks are exact, so they keep the weights of a detector
# without bias; recalibration from fits this short would learn their errors: tested on its own)
#: Structure-only runs (layout, colours, the SMPL-X path): the least work running every stage.
SMOKE = RegisterConfig(views=3, image_height=160, iterations=0.1, warm_iterations=1.0,
                       shape_frames=1, shape_rounds=1, surface_samples=500)  # fmt: skip


def _regressor(body):
    cano = body.canonical()
    v, j = cano.vertices[0].numpy(), cano.joints[0].numpy()
    rng = np.random.default_rng(0)
    # body landmarks at joints, hands and face at joints + vertices of those parts
    pts = np.concatenate([j[:: max(1, len(j) // 40)][:40],
                          v[rng.choice(len(v), len(LANDMARKS) - 40, replace=False)]])  # fmt: skip
    return fit_regressor(list(LANDMARKS), pts[: len(LANDMARKS)], v, j)


@pytest.fixture(scope="module")
def projecting(minimal_subject):
    """(truth, its body, a landmark regressor, the exact landmarks of every scan)."""
    truth = Subject.open(minimal_subject)
    true_body = open_subject_body(truth, None, None)
    reg = _regressor(true_body)
    known = {}
    for split in ("train", "test"):
        for take in truth.all_takes(split):
            params = read_take_params(take, true_body)
            with torch.no_grad():
                out = true_body(params)
                lm = reg(out.vertices, out.joints).numpy()
            for i, f in enumerate(take.frames):
                known[scan_key(read_scan_pkl(take.mesh_file(f)).vertices)] = lm[i]
    return truth, true_body, reg, known


@pytest.fixture(scope="module")
def registered(minimal_subject, projecting, tmp_path_factory):
    truth, _, reg, known = projecting
    before = sorted(p.relative_to(minimal_subject) for p in Path(minimal_subject).rglob("*"))
    out = tmp_path_factory.mktemp("registered") / "subject"
    report = register_subject(minimal_subject, out, config=TINY,
                              detector=ProjectingDetector(known), regressor=reg)  # fmt: skip
    after = sorted(p.relative_to(minimal_subject) for p in Path(minimal_subject).rglob("*"))
    assert before == after  # nothing written into the input
    return truth, out, report


def test_register_recovers_the_true_registration(registered):
    truth, out, report = registered
    subject = Subject.open(out)  # a complete subject in the input's layout
    assert subject.body_model == "anny"
    assert sorted(t.path.name for t in subject.all_takes("train")) == ["Take1"]
    errors = []
    for split in ("train", "test"):
        for take, mine in zip(truth.all_takes(split), subject.all_takes(split), strict=True):
            assert mine.frames == take.frames
            for f in take.frames:
                a = trimesh.load(take.registration_ply(f), process=False).vertices
                b = trimesh.load(mine.registration_ply(f), process=False).vertices
                errors.append(np.linalg.norm(a - b, axis=1).mean())
    assert np.mean(errors) < 0.015, errors  # mean per-vertex error < 1.5 cm at test sizes
    assert np.abs(subject.shape - truth.shape).max() < 0.25
    rep = json.loads((out / "register_report.json").read_text())
    frame = rep["frames"][0]
    assert frame["landmarks"]["body"] >= 18 and frame["reprojection_px"] < 1.0
    # the take's frames before the last were fitted again backwards; the forward fit's
    # report is kept beside a kept refit
    sweep = frame["backward"]
    assert sweep["kept"] == ("backward" if sweep["energy_backward"] < sweep["energy_forward"]
                             else "forward")  # fmt: skip
    forward = frame.get("forward", frame)
    stages = [s["stage"] for s in forward["stages"]]
    fitted = ["global", "body", "surface", "finger_search", "hands", "face", "expression"]
    # the first frame is fitted again once the clothing thickness is known
    again = ["surface_in_clothing", "hands_in_clothing", "face_in_clothing", "refit_in_clothing"]
    assert stages == fitted + again, stages
    assert [s["stage"] for s in rep["frames"][1].get("forward", rep["frames"][1])["stages"]] \
        == fitted
    assert "backward" not in rep["frames"][2]  # a take's last frame is not swept
    for key in ("seconds_render", "seconds_detect", "seconds_fit", "landmark_error_mm"):
        assert key in frame
    assert report["seconds_per_frame"] > 0


def test_backward_sweep_recovers_a_badly_started_frame(minimal_subject, projecting):
    truth, true_body, reg, known = projecting
    registrar = Registrar(true_body, ProjectingDetector(known), reg, TINY)
    take = find_takes(Path(minimal_subject))[0]
    scans = [_load_scan(take, f) for f in take.frames[:2]]
    targets = [registrar.frame_target(s.vertices.astype(np.float64), s.faces, c)
               for s, c in scans]  # fmt: skip
    good, report = registrar.fit_target(targets[1], None)
    # frame 0 as a poor forward fit leaves it: 4 cm off and with a wrong expression
    bad = good.detach()
    bad.transl = bad.transl + torch.tensor([0.04, 0.0, 0.0])
    bad.expression = bad.expression + 0.3
    states, reports = [bad, good], [{"seconds": 1.0}, report]
    registrar.refit_backward(targets, states, reports)
    sweep = reports[0]["backward"]
    assert sweep["kept"] == "backward" and sweep["energy_backward"] < sweep["energy_forward"]
    assert registrar.frame_energy(states[0], targets[0]) == pytest.approx(
        sweep["energy_backward"], rel=1e-4
    )
    assert reports[0]["forward"] == {"seconds": 1.0} and "backward" not in reports[1]
    with torch.no_grad():
        true_v = true_body(read_take_params(truth.all_takes("train")[0], true_body)).vertices[0]

        def error(state):
            return float((true_body(registrar.params(state)).vertices[0] - true_v).norm(dim=-1)
                         .mean())  # fmt: skip

    assert error(states[0]) < 0.015 < error(bad), (error(states[0]), error(bad))


@pytest.mark.slow
def test_training_runs_on_our_registrations(registered, tmp_path):
    from xavatar.methods import get_method

    _, out, _ = registered
    method = get_method("xavatar")
    config = small_config("xavatar", train__steps=2)
    method.fit(out, tmp_path / "run", config)
    log = (tmp_path / "run" / "log.csv").read_text().splitlines()
    assert len(log) >= 3  # header + 2 steps


class _Nobody:
    name = "nobody"

    def detect(self, image):
        return Detection2D.empty()


def test_bad_inputs_get_one_line_errors(minimal_subject, tmp_path, capsys):
    reg = _regressor(open_subject_body(Subject.open(minimal_subject), None, None))
    with pytest.raises(RegistrationError, match="no person found"):
        register_subject(minimal_subject, tmp_path / "a", config=TINY, detector=_Nobody(),
                         regressor=reg)  # fmt: skip
    empty = tmp_path / "empty" / "train" / "Take1" / "meshes_pkl"
    empty.mkdir(parents=True)
    with pytest.raises(DataError, match="empty take"):
        register_subject(tmp_path / "empty", tmp_path / "b", detector=_Nobody(), regressor=reg)
    with pytest.raises(DataError, match="inside --data"):
        register_subject(minimal_subject, Path(minimal_subject) / "out", detector=_Nobody(),
                         regressor=reg)  # fmt: skip
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("mine")
    assert main(["register", "--data", str(minimal_subject), "--out", str(busy)]) == 2
    assert "not empty" in capsys.readouterr().err and (busy / "keep.txt").read_text() == "mine"
    bad = tmp_path / "bad" / "train" / "Take1" / "meshes_pkl"
    bad.mkdir(parents=True)
    (bad / "mesh-f00001.pkl").write_bytes(b"not a pickle")
    assert main(["register", "--data", str(tmp_path / "bad"), "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "mesh-f00001.pkl" in err[0]


def test_plain_mesh_folders_are_registered_with_their_colours(minimal_subject, tmp_path):
    truth = Subject.open(minimal_subject)
    true_body = open_subject_body(truth, None, None)
    reg = _regressor(true_body)
    take = truth.all_takes("train")[0]
    params = read_take_params(take, true_body)
    with torch.no_grad():
        out = true_body(params)
        lm = reg(out.vertices, out.joints).numpy()
    plain = tmp_path / "plain"
    plain.mkdir()
    known, colours = {}, []
    for i, f in enumerate(take.frames[:2]):
        scan = read_scan_pkl(take.mesh_file(f))
        rgb = take.scan_colors(f, scan)
        colours.append(rgb)
        trimesh.Trimesh(scan.vertices, scan.faces, vertex_colors=rgb, process=False).export(
            plain / f"scan_{i:03d}.ply"
        )
        known[scan_key(scan.vertices)] = lm[i]
    dst = tmp_path / "subject"
    report = register_subject(plain, dst, config=SMOKE, detector=ProjectingDetector(known),
                              regressor=reg)  # fmt: skip
    subject = Subject.open(dst)
    (mine,) = subject.all_takes("train")
    assert mine.frames == [1, 2] and report["frames"][1]["source"].endswith("scan_001.ply")
    # the landmark definitions were re-made from the take's first fits (both frames)
    assert report["recalibration"]["frames"] == 2 and report["recalibration"]["landmarks"] > 0
    for f, rgb in zip(mine.frames, colours, strict=True):
        scan = read_scan_pkl(mine.mesh_file(f))
        assert np.array_equal(mine.scan_colors(f, scan), rgb)  # colours survive exactly


def test_smplx_registration_writes_an_smplx_subject(minimal_subject, smplx_dir, smplx_body,
                                                     tmp_path):  # fmt: skip
    """The SMPL-X path end to end (landmarks: the true Anny landmarks seen as SMPL-X ones, so
    only the layout is checked, not the accuracy)."""
    truth = Subject.open(minimal_subject)
    true_body = open_subject_body(truth, None, None)
    reg_anny, reg_smplx = _regressor(true_body), _regressor(smplx_body)
    known = {}
    for take in truth.all_takes("train") + truth.all_takes("test"):
        with torch.no_grad():
            out = true_body(read_take_params(take, true_body)[0])
            lm = reg_anny(out.vertices, out.joints).numpy()[0]
        known[scan_key(read_scan_pkl(take.mesh_file(take.frames[0])).vertices)] = lm
    dst = tmp_path / "smplx_subject"
    register_subject(minimal_subject, dst, body="smplx", body_model_dir=smplx_dir, config=SMOKE,
                     detector=ProjectingDetector(known), regressor=reg_smplx,
                     frames=[1])  # fmt: skip
    subject = Subject.open(dst)
    assert subject.body_model == "smplx" and subject.shape.shape == (10,)
    (mine,) = subject.all_takes("train")
    assert mine.params_file(mine.frames[0]).name == "mesh-f00001_smplx.pkl"
    assert np.isfinite(trimesh.load(mine.registration_ply(1), process=False).vertices).all()
