"""Finger chains from the rest skeleton, the finger-curl search recovering known curls from a
scan, and the hand-region Chamfer term pulling a finger onto the scan."""

import numpy as np
import pytest
import torch

from xavatar.fitting.fit import Fitter, ScanTarget, Stage
from xavatar.fitting.hands import CURL_LEVELS, finger_chains, search_finger_curls
from xavatar.fitting.landmarks import fit_regressor
from xavatar.fitting.poser import Poser


def _fitter(body):
    cano = body.canonical()
    v, j = cano.vertices[0].numpy(), cano.joints[0].numpy()
    reg = fit_regressor([f"j{i}" for i in range(0, len(j), 4)], j[::4], v, j)
    return Fitter(body, Poser(body), reg, {"all": np.arange(len(j[::4]))})


def _posed(fitter, rotations):
    with torch.no_grad():
        v, _ = fitter.poser(rotations, torch.zeros(1, 3), None)
    return v[0].numpy().astype(np.float64)


@pytest.mark.parametrize("backend", ["anny", "smplx"])
def test_finger_chains_curl_towards_the_palm(backend, anny_body, smplx_body):
    body = anny_body if backend == "anny" else smplx_body
    chains = finger_chains(body)
    assert set(chains) == {"left_hand", "right_hand"}
    fitter = _fitter(body)
    j = body.num_bones
    for side, fingers in chains.items():
        assert len(fingers) == 5
        if backend == "anny":
            names = [body.bone_names[b] for b in fingers[0].bones]
            assert all(n.startswith("finger1-") for n in names), names  # the thumb comes first
        rot = torch.zeros(1, j, 3)
        for f in fingers[1:]:
            assert np.allclose(np.linalg.norm(f.axes, axis=1), 1.0)
            rot[0, f.bones] = torch.from_numpy(f.axes * f.limits[:, None]).float()
        flat, fist = _posed(fitter, torch.zeros(1, j, 3)), _posed(fitter, rot)
        wrist = body.canonical().joints[0, body.parents[fingers[1].bones[0]]].numpy()
        part = 2 if side == "left_hand" else 3
        hand = (body.part_labels == part).numpy()
        # a full curl brings the four fingers' farthest points at least 3 cm closer to the
        # wrist (a fist), without moving anything but the hand
        reach_flat = np.linalg.norm(flat[hand] - wrist, axis=1).max()
        reach_fist = np.linalg.norm(fist[hand] - wrist, axis=1).max()
        assert reach_fist < reach_flat - 0.03, (side, reach_flat, reach_fist)
        assert np.abs(fist[~hand] - flat[~hand]).max() < 1e-5


def test_search_recovers_known_curls_and_the_chamfer_term_refines(anny_body):
    body = anny_body
    fitter = _fitter(body)
    fingers = finger_chains(body)["left_hand"]
    j = body.num_bones
    truth_levels = [1, 0, 4, 4, 2]  # a "point"-like hand: index straight, middle/ring curled
    truth = torch.zeros(1, j, 3)
    for f, level in zip(fingers, truth_levels, strict=True):
        curl = f.axes * (f.limits * CURL_LEVELS[level])[:, None]
        truth[0, f.bones] = torch.from_numpy(curl).float()
    scan_v = _posed(fitter, truth)
    zero = torch.zeros(1, 3)
    expr = torch.zeros(1, fitter.poser.expression_basis.shape[0])
    rot, report = search_finger_curls(fitter, torch.zeros(1, j, 3), zero, expr, None, scan_v,
                                      {"left_hand": finger_chains(body)["left_hand"]})  # fmt: skip
    levels = report["left_hand"]["levels"]
    # a finger already at the right curl (the straight index) may keep the fit's rotations
    got = [0 if lv == -1 else lv for lv in levels]
    assert got == truth_levels, levels
    before, after = report["left_hand"]["chamfer_mm"]
    assert after < 0.2 * before
    hand = (body.part_labels == 2).numpy()
    err = np.linalg.norm(_posed(fitter, rot)[hand] - scan_v[hand], axis=1).mean()
    assert err < 1e-3

    # between two levels: the hand-region Chamfer term pulls the middle finger towards the scan
    target = truth.clone()
    middle = fingers[2]
    target[0, middle.bones] = torch.from_numpy(middle.axes * (middle.limits * 0.8)[:, None]).float()
    scan_v = _posed(fitter, target)
    scan = ScanTarget.from_mesh(scan_v, body.faces.numpy(), 500)
    state = fitter.initial_state(1)
    state.rotations = truth.clone()  # middle at 1.0 (the nearest level), truth at 0.8
    stage = Stage("hand", ("left_hand",), 6, landmarks={}, hand_surface=1.0, hand_prior=0.0)
    out, log = fitter.run(state, [stage], torch.zeros(1, 1, 3), torch.zeros(1, 1), [scan])
    assert log[0]["energy_end"] < 0.6 * log[0]["energy_start"], log
    tips = (body.skinning_weights.argmax(1) == int(middle.bones[2])).numpy()
    e0 = np.linalg.norm(_posed(fitter, truth)[tips] - scan_v[tips], axis=1).mean()
    e1 = np.linalg.norm(_posed(fitter, out.rotations)[tips] - scan_v[tips], axis=1).mean()
    # measured 21 → 14 mm: a partial pull (the curled neighbours offer other close surfaces);
    # the discrete search above does the large corrections
    assert e1 < 0.8 * e0, (e0, e1)
