"""Joint positions → pose with the fitting library's stages: accuracy with and without noise,
jitter (jerk), absent joints at rest, rotations through ±π across windows, other frame rates."""

import numpy as np
import pytest
import torch

from tests.motion.helpers import smooth_anny_motion
from xavatar.motion.fit import fit_joints, jerk, smooth_sequence
from xavatar.motion.importer import motion_params
from xavatar.motion.skeletons import SMPLH_JOINTS, SMPLX_JOINTS, TARGET_BONES

_NAMES = [n for n in SMPLX_JOINTS if n in TARGET_BONES["anny"]]
_BODY = [n for n in SMPLH_JOINTS[:22] if n in TARGET_BONES["anny"]]


@pytest.fixture(autouse=True)
def _one_thread():
    """The fit is thousands of small tensor operations: a second OpenMP thread only adds
    synchronisation (on a loaded 2-core machine these tests ran 20× slower with two)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _joints(body, params):
    """(T, J, 3) joints through the fast poser (exact for Anny's joints: < 2e-5 m)."""
    from xavatar.fitting.poser import Poser

    with torch.no_grad():
        poser = Poser(body, expressions=False)
        return poser(poser.rotations_of(params), params.transl)[1]


def _fit_file(tmp_path, body, joints, names, fps=30.0):
    """Write the joint positions as an npz (Z up) and import them."""
    zup = joints @ np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]).T
    np.savez(tmp_path / "j.npz", joints=zup, names=np.array(names), fps=fps, up="z")
    return motion_params(tmp_path / "j.npz", body, fps)


def test_joint_positions_fit_accuracy_and_jerk(anny_body, tmp_path):
    body = anny_body
    bones = [TARGET_BONES["anny"][n][0] for n in _NAMES]
    idx = [body.bone_names.index(b) for b in bones]
    finger = torch.tensor(["finger" in b for b in bones])
    params, _ = smooth_anny_motion(body, bones, 40, 30.0, seed=2)
    clean = _joints(body, params)[:, idx]
    truth_jerk = jerk(clean)
    rng = np.random.default_rng(0)
    measured = {}
    for noise in (0.0, 0.01):
        joints = clean.numpy() + rng.normal(0, noise, clean.shape)
        got, report = _fit_file(tmp_path, body, joints, _NAMES)
        out = _joints(body, got)[:, idx]
        e = (out - clean).norm(dim=-1) * 1000
        noisy_in = jerk(torch.from_numpy(joints))
        measured[noise] = (float(e[:, ~finger].mean()), float(e[:, finger].mean()), jerk(out))
        assert abs(report["jerk_mm_per_frame3"]["input"] - noisy_in) < 0.01
    # measured: no noise body 0.9 mm, fingers 0.6 mm; 1 cm noise 6.0 / 5.9 mm
    (b0, f0, j0), (b1, f1, j1) = measured[0.0], measured[0.01]
    assert b0 < 15.0 and f0 < 8.0 and b1 < 25.0 and f1 < 25.0, measured
    # jerk (mm/frame³): truth 7.8, noisy input 69.9, output 8.3 (no noise: 7.6) — no jitter
    # beyond the input's, and close to the motion's own
    assert j1 < 0.25 * noisy_in and j1 < 1.5 * truth_jerk and abs(j0 - truth_jerk) < 1.0, (
        j0, j1, truth_jerk, noisy_in)  # fmt: skip


def test_absent_joints_stay_at_rest(anny_body, tmp_path):
    body = anny_body
    names = [n for n in SMPLH_JOINTS if n in TARGET_BONES["anny"] and not n.startswith("right_")
             or n in ("right_hip", "right_knee", "right_ankle", "right_collar",
                      "right_shoulder", "right_elbow")]  # fmt: skip
    bones = [TARGET_BONES["anny"][n][0] for n in names]
    params, _ = smooth_anny_motion(body, bones, 12, 30.0, seed=1)
    idx = [body.bone_names.index(b) for b in bones]
    got, report = _fit_file(tmp_path, body, _joints(body, params)[:, idx].numpy(), names)
    rotations = body.local_rotations(got)
    # no right wrist, fingers or toes among the targets: those bones keep the rest rotation
    for bone in ("lowerarm01.R", "wrist.R", "finger2-1.R", "finger1-3.L", "toe3-1.R", "head"):
        k = body.bone_names.index(bone)
        assert float(rotations[:, k].abs().max()) == 0.0, bone
        assert bone in report["target_bones_at_rest"]
    e = (_joints(body, got)[:, idx] - _joints(body, params)[:, idx]).norm(dim=-1)
    assert float(e.mean()) < 0.005  # measured 0.6 mm


def test_turning_through_pi_across_windows_and_frame_rates(anny_body):
    body = anny_body
    bones = [TARGET_BONES["anny"][n][0] for n in _BODY]
    idx = [body.bone_names.index(b) for b in bones]
    params, _ = smooth_anny_motion(body, bones, 48, 60.0, seed=5)
    spin = torch.linspace(0, 7.0, 48)  # more than one turn: the root passes ±π and 2π
    params.global_orient = params.global_orient + torch.stack([0 * spin, spin, 0 * spin], 1)
    clean = _joints(body, params)[:, idx]
    finger = [False] * len(bones)
    one, _ = fit_joints(clean, idx, finger, body, window=48, fps=60.0)
    windows, report = fit_joints(clean, idx, finger, body, window=24, overlap=8, fps=60.0)
    energy = report["fit"]["energy"]  # [start, end] per window (3) and stage (2)
    assert len(energy) == 6 and all(end <= start for start, end in energy)
    for got in (one, windows):
        e = (_joints(body, got)[:, idx] - clean).norm(dim=-1) * 1000
        # measured: max 10.3 / 10.8 mm (first and last frames), mean 1.3 / 1.6 mm
        assert float(e.max()) < 15.0 and float(e.mean()) < 3.0, (float(e.max()), float(e.mean()))
    # the cross-faded windows agree with one window and add no jerk at their seams
    a, b = _joints(body, one)[:, idx], _joints(body, windows)[:, idx]
    assert float((a - b).norm(dim=-1).max()) < 0.008  # measured 4.6 mm
    assert jerk(b) < 1.2 * jerk(a)  # measured 1.78 vs 1.76 mm/frame³


def test_smooth_sequence_is_the_banded_least_squares_solution():
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(9, 2, 3, generator=gen, dtype=torch.float64)
    w = torch.tensor([0.5, 4.0])
    got = smooth_sequence(x, w)
    d = np.zeros((7, 9))
    for i in range(7):
        d[i, i : i + 3] = (1.0, -2.0, 1.0)
    for k in range(2):
        want = np.linalg.solve(np.eye(9) + float(w[k]) * d.T @ d, x[:, k].numpy())
        np.testing.assert_allclose(got[:, k].numpy(), want, atol=1e-12)
    assert torch.equal(smooth_sequence(x[:2], w), x[:2])  # too short to have an acceleration
