"""RGB-D training (seed §2.6): point-cloud frames, their sampling, a short run, PINA, errors."""

import csv

import numpy as np
import pytest

from tests.conftest import small_config
from xavatar.body import PartLabel
from xavatar.cli import main
from xavatar.data.subject_body import open_subject_body
from xavatar.data.xhumans import Subject
from xavatar.errors import DataError, XAvatarError
from xavatar.methods import get_method, load_run
from xavatar.run import read_run_record
from xavatar.train.data import CLOUD_SHARES, load_cloud_frames, sample_cloud_batch

XAVATAR = get_method("xavatar")
#: RGB-D runs at test sizes (on top of conftest.SMALL).
SMALL_RGBD = {"train__eikonal_points": 200, "train__val_points": 400}


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def rgbd_config(method="xavatar", **fields):
    config = small_config(method, **{**SMALL_RGBD, **fields})
    rgbd = get_method(method).config("quick", "rgbd")
    config.model, train = rgbd.model, rgbd.train
    for k, v in vars(config.train).items():  # the test sizes on top of the RGB-D preset
        if k in ("points_per_frame", "normal_points", "color_points", "val_points", "log_every",
                 "rgb_start", "val_every", "eikonal_points", "steps"):  # fmt: skip
            setattr(train, k, v)
    config.train = train
    return config


@pytest.fixture(scope="module")
def cloud_frames(tiny_subject, anny_body):
    subject = Subject.open(tiny_subject)
    return load_cloud_frames(subject, "train", open_subject_body(subject, None, None))


def test_cloud_frames_lie_on_the_scan_and_carry_registration_labels(cloud_frames, tiny_subject):
    """Each depth point back-projects onto its frame's scan (translation-free, as the
    registration), with normals from the depth that agree with the scan's."""
    import trimesh

    from xavatar.data.params import read_take_params
    from xavatar.data.xhumans import read_scan_pkl

    subject = Subject.open(tiny_subject)
    f = cloud_frames[0]
    take = next(t for t in subject.all_takes("train") if t.name == f.take)
    scan = read_scan_pkl(take.mesh_file(f.frame))
    transl = read_take_params(take, open_subject_body(subject, None, None)).transl[0].numpy()
    mesh = trimesh.Trimesh(scan.vertices - transl, scan.faces, process=False)
    closest, dist, tri = trimesh.proximity.closest_point(mesh, f.points[::20])
    assert np.median(dist) < 0.002, np.median(dist)  # on the surface (renders of the scan)
    cos = np.abs((mesh.face_normals[tri] * f.normals[::20]).sum(-1))
    assert np.median(cos) > 0.95
    assert set(np.unique(f.labels)) <= {int(p) for p in PartLabel}
    assert (f.labels == PartLabel.BODY).mean() > 0.3
    assert f.colors.min() >= 0 and f.colors.max() <= 1


def test_part_aware_cloud_sampling_snaps_hands_to_the_registration(cloud_frames):
    rng = np.random.default_rng(0)
    batch = sample_cloud_batch(cloud_frames[:2], 1200, rng, part_aware=True)
    n = batch.points.shape[1]
    labels = batch.labels.numpy()
    scale = n / sum(CLOUD_SHARES.values())
    assert abs((labels == PartLabel.BODY).sum() - CLOUD_SHARES["body"] * scale) <= 2
    for b, f in enumerate(cloud_frames[:2]):
        reg = np.asarray(f.registration.vertices)
        for lab in (PartLabel.LEFT_HAND, PartLabel.RIGHT_HAND):
            cols = labels == lab
            w = batch.weights[b, cols].numpy()
            assert np.all(w == w[0])  # a part is in or out as a whole
            if w[0] > 0:  # visible: the points are registration hand vertices
                d = np.min(np.linalg.norm(batch.points[b, cols].numpy()[:, None] - reg[None],
                                          axis=-1), axis=1)  # fmt: skip
                assert d.max() < 1e-6
            else:  # not visible in this frame: the frame has no point of that part
                assert not (f.labels == lab).any()
    plain = sample_cloud_batch(cloud_frames[:2], 300, rng, part_aware=False)
    assert plain.labels is None and plain.points.shape == (2, 300, 3)
    assert float(plain.weights.min()) == 1.0


def test_cloud_batches_carry_anchors_and_their_starts_reach_the_surface(cloud_frames, anny_body):
    """Every sampled cloud point's anchor is its nearest registration vertex; the RGB-D step
    with registration starts (free points without an anchor: the part-aware search) gives the
    same surface loss as the plain search and gradients that reach the fields."""
    import torch

    from xavatar.model.avatar import XAvatar
    from xavatar.train import losses as L
    from xavatar.train.trainer import TrainStep

    rng = np.random.default_rng(1)
    frames = cloud_frames[:2]
    batch = sample_cloud_batch(frames, 300, rng, part_aware=True)
    batch.free = torch.from_numpy(np.stack([f.points[:40] for f in frames]) + 0.05)
    for b, f in enumerate(frames):
        nearest = f.registration.kdtree.query(batch.points[b].numpy())[1]
        reg = np.asarray(f.registration.vertices)
        d_anchor = np.linalg.norm(reg[batch.anchors[b].numpy()] - batch.points[b].numpy(), axis=1)
        d_best = np.linalg.norm(reg[nearest] - batch.points[b].numpy(), axis=1)
        assert np.allclose(d_anchor, d_best, atol=1e-6)
    config = rgbd_config()
    torch.manual_seed(0)
    avatar = XAvatar(config.model, anny_body)
    cond = torch.stack([f.cond for f in frames])
    tfs = torch.stack([f.tfs for f in frames])
    terms = {}
    for starts in (False, True):
        config.train.registration_starts = starts
        step = TrainStep(avatar, L.BodyPriors(anny_body), config.train)
        terms[starts] = step(batch, cond, tfs, 0)
    assert torch.isclose(terms[True]["sdf"], terms[False]["sdf"], rtol=0.05)
    assert torch.isfinite(terms[True]["free"])
    avatar.zero_grad()
    terms[True]["total"].backward()
    assert all(torch.isfinite(p.grad).all() for p in avatar.parameters() if p.grad is not None)
    assert float(avatar.shape_net.layers[-1].bias.grad.abs().sum()) > 0


@pytest.mark.slow
def test_short_rgbd_training_lowers_loss_and_held_out_surface_error(tiny_subject, tmp_path):
    out = tmp_path / "run"
    config = rgbd_config(train__steps=30, train__val_every=30, train__rgb_start=15,
                         train__points_per_frame=400)  # fmt: skip
    config.train.warmup_steps = 3  # the quick preset's 30-step warm-up would span the run
    # the training from a start that has something to learn (the depth prior's start is
    # already within ~2 mm: test_depth_prior_lies_on_the_carried_scans), at a rate for 30 steps
    config.model.geometry_prior, config.train.lr = "body", 2e-3
    s = XAVATAR.fit(tiny_subject, out, config, mode="rgbd")
    rows = _rows(out / "log.csv")
    sdf = [float(r["sdf"]) for r in rows]
    assert np.mean(sdf[-8:]) < 0.85 * np.mean(sdf[:8]), (sdf[:8], sdf[-8:])
    assert rows[-1]["occ"] == "nan" and rows[-1]["bone"] == "nan"  # no occupancy, no bones
    assert rows[-1]["eikonal"] != "nan" and rows[-1]["rgb"] != "nan"
    val = _rows(out / "val.csv")
    first, last = float(val[0]["surface_error_mm"]), float(val[-1]["surface_error_mm"])
    assert last < 0.9 * first, (first, last)
    assert s["val_surface_mm"] == pytest.approx(last, abs=1e-4) and s["val_accuracy"] is None
    record = read_run_record(out)
    assert record.mode == "rgbd" and record.config["model"]["geometry"] == "sdf"
    model, _ = load_run(out)  # an SDF run animates through the same zero level set
    body = model.body
    params = body.zero_params(1)
    mesh = model.posed_meshes(params, 48, "fast")(0)
    assert len(mesh.vertices) > 500 and mesh.colors.shape == mesh.vertices.shape


def test_pina_is_snarf_in_rgbd_mode(tiny_subject, tmp_path):
    out = tmp_path / "pina"
    args = ["baseline", "pina", "--data", str(tiny_subject), "--out", str(out),
            "--max-steps", "1", "--train.points-per-frame", "200", "--train.val-every", "1000",
            "--train.eikonal-points", "100", "--train.val-points", "100"]  # fmt: skip
    assert main(args) == 0
    record = read_run_record(out)
    cfg = record.config
    assert record.method == "snarf" and record.mode == "rgbd"
    assert cfg["model"]["geometry"] == "sdf" and cfg["model"]["condition"] == "pose"
    assert cfg["train"]["part_aware"] is False and cfg["train"]["rig"] == "body_only"
    assert cfg["train"]["lambda_bone"] == 0 and cfg["train"]["lambda_eikonal"] == 0.5
    assert get_method("snarf").rgbd_display_name == "PINA"


def test_rgbd_input_errors(tiny_subject, minimal_subject, tmp_path, capsys):
    cases = [
        # the minimal subject has no RGB-D renders
        (["train", "--data", str(minimal_subject), "--out", str(tmp_path / "a"), "--mode",
          "rgbd"], "missing file"),  # fmt: skip
        (["train", "--data", str(tiny_subject), "--out", str(tmp_path / "b"), "--mode", "rgbd",
          "--model.geometry", "occupancy"], "--mode rgbd trains the sdf geometry"),  # fmt: skip
        (["baseline", "pina", "--data", str(tiny_subject), "--out", str(tmp_path / "c"),
          "--mode", "scan"], "RGB-D only"),  # fmt: skip
        (["train", "--data", str(tiny_subject), "--out", str(tmp_path / "d"), "--mode", "rgbd",
          "--train.cloud-max-distance", "0.00001"],
         "within 1e-05 m of the registration"),  # fmt: skip
        (["train", "--data", str(tiny_subject), "--out", str(tmp_path / "f"), "--mode", "rgbd",
          "--model.geometry-prior", "scans"], "the scans geometry prior needs --mode scan"),
        (["train", "--data", str(tiny_subject), "--out", str(tmp_path / "g"),
          "--model.geometry-prior", "depth"], "the depth geometry prior needs --mode rgbd"),
    ]
    for args, needle in cases:
        assert main(args) == 2, args
        err = capsys.readouterr().err.strip()
        assert needle in err and len(err.splitlines()) == 1, err
    with pytest.raises(XAvatarError, match="geometry"):
        XAVATAR.fit(tiny_subject, tmp_path / "e", small_config(), mode="rgbd")
    assert not (tmp_path / "e").exists()  # refused before anything was written


def test_cloud_frames_refuse_far_clouds(tiny_subject, anny_body):
    subject = Subject.open(tiny_subject)
    with pytest.raises(DataError, match="within"):
        load_cloud_frames(subject, "test", open_subject_body(subject, None, None),
                          max_distance=1e-6)  # fmt: skip


def test_depth_prior_lies_on_the_carried_scans(tiny_subject):
    """The ``depth`` prior (RGB-D's ``scans`` prior): train depth images fused in the canonical
    pose give a signed distance whose zero level lies on the train scans carried there
    (which RGB-D training never reads) — clothes included, where the naked body's prior is
    off; the hands are the body's own."""
    import torch

    from xavatar.model.avatar import build_prior
    from xavatar.train.displacements import canonical_scans, fused_depth_surface

    subject = Subject.open(tiny_subject)
    body = open_subject_body(subject, None, None)
    model = get_method("xavatar").config("quick", "rgbd").model
    assert model.geometry_prior == "depth"
    hands = (int(PartLabel.LEFT_HAND), int(PartLabel.RIGHT_HAND))
    surface = fused_depth_surface(subject, body, 12, hands)
    fused, naked = build_prior(model, body, surfaces=[surface]), build_prior(model, body)
    on_fused, on_body = [], []
    for vertices, _ in canonical_scans(subject, body, 4):
        x = torch.from_numpy(vertices)
        with torch.no_grad():
            on_fused.append(fused.distance(x).abs().numpy())
            on_body.append(naked.distance(x).abs().numpy())
    on_fused, on_body = np.concatenate(on_fused), np.concatenate(on_body)
    assert np.median(on_fused) < 0.004, np.median(on_fused)
    assert np.mean(on_fused) < 0.7 * np.mean(on_body), (np.mean(on_fused), np.mean(on_body))
    # the solid, not just its surface: inside where most carried scans are inside (the scans
    # prior's median), on a 2 cm grid over the body
    from xavatar.model.meshing import winding_numbers

    cano = body.canonical_vertices.numpy()
    lo, hi = cano.min(0) - 0.05, cano.max(0) + 0.05
    grid = np.stack(np.meshgrid(*[np.arange(lo[c], hi[c], 0.02) for c in range(3)],
                                indexing="ij"), -1).reshape(-1, 3)  # fmt: skip
    carried = canonical_scans(subject, body, 4)
    scans_inside = np.median([winding_numbers(v, f, grid) > 0.5 for v, f in carried], 0) > 0.5
    with torch.no_grad():
        fused_inside = (fused.distance(torch.from_numpy(grid).float()) < 0).numpy()
    iou = (scans_inside & fused_inside).sum() / (scans_inside | fused_inside).sum()
    assert iou > 0.85, iou
    hand = torch.from_numpy(body.canonical_vertices.numpy()[np.isin(body.part_labels.numpy(),
                                                                     hands)])  # fmt: skip
    with torch.no_grad():
        diff = (fused.distance(hand) - naked.distance(hand)).abs().numpy()
    # the voxels of the hand grids are the body's; at the wrist they blend with the arm's
    assert np.median(diff) == 0 and np.percentile(diff, 90) < 1e-3, np.percentile(diff, 90)
