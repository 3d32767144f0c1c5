"""Shape estimation's schedule: started at the true pose and shape, one round stays there even
when the landmarks carry a detector-like bias (issue 13: at the former landmark weight the
bias pulled the shape off; the scan surface alone has no gradient there), when the frame has
an expression the start does not (the round fits it rather than bending the head's shape),
and when a hand is fitted wrong (the round turns the hands down)."""

from dataclasses import replace

import numpy as np
import torch

from tests.conftest import random_params
from tests.fitting.test_fit import _landmarks
from xavatar.fitting.fit import FitState, Fitter, ScanTarget
from xavatar.fitting.poser import Poser
from xavatar.register.pipeline import _shape_stages


def _scene(body, params, bias_m=0.0, expressions=False):
    """Fitter at the true shape, the posed scan and its landmarks (each ``bias_m`` off in its
    own direction) → (fitter, poser, scan, targets, conf, groups)."""
    reg, _, _ = _landmarks(body, count=40)
    count = reg.weight.shape[0]
    rng = np.random.default_rng(0)
    with torch.no_grad():
        posed = body(params)
        bias = rng.normal(size=(count, 3))
        bias = bias_m * bias / np.linalg.norm(bias, axis=1, keepdims=True)
        targets = reg(posed.vertices, posed.joints) + torch.from_numpy(bias).float()
    conf = torch.ones(targets.shape[:2])
    groups = dict(zip(("body", "left_hand", "right_hand", "face"),
                      np.array_split(np.arange(count), 4), strict=True))  # fmt: skip
    poser = Poser(body, shape=body.subject_shape[0].clone(), shape_step=0.05,
                  expressions=expressions)  # fmt: skip
    fitter = Fitter(body, poser, reg, groups, shape_bounds=(0.0, 1.0))
    scan = ScanTarget.from_mesh(posed.vertices[0].numpy(), body.faces.numpy(), 3000)
    return fitter, poser, scan, targets, conf, groups


def _moved(fitter, poser, start, stages, targets, conf, scan, vertices=None) -> float:
    """Mean canonical distance (mm) of the fitted shape from the true one (over ``vertices``)."""
    state, _ = fitter.run(start, stages, targets, conf, [scan])
    offset = (poser.shape_center + state.shape_offset).clamp(0, 1) - poser.shape_center
    shift = torch.einsum("s,svc->vc", offset, poser.shape_basis).norm(dim=-1)  # linear about it
    return float(shift.mean() if vertices is None else shift[vertices].mean()) * 1e3


def test_a_shape_round_from_the_truth_stays_there_against_biased_landmarks(anny_body):
    body = anny_body
    params = random_params(body, batch_size=1, scale=0.1, expression=False)
    # every landmark 2 cm off in its own direction, as MediaPipe's are on clean renders
    fitter, poser, scan, targets, conf, groups = _scene(body, params, bias_m=0.02)
    start = FitState(poser.rotations_of(params).float(), params.transl.float(),
                     torch.zeros(1, 0), torch.zeros(body.n_shape))  # fmt: skip
    stages = _shape_stages(0.3)
    kept = _moved(fitter, poser, start, stages, targets, conf, scan)
    # the same round with the landmarks weighted as the surface
    strong = [replace(s, landmarks={g: 1.0 for g in groups}) for s in stages]
    pulled = _moved(fitter, poser, start, strong, targets, conf, scan)
    assert kept < 1.0, kept
    assert pulled > 2.0 * kept and pulled > 1.0, (kept, pulled)  # the check sees a bias


def test_a_shape_round_fits_the_expression_instead_of_the_heads_shape(anny_body):
    body = anny_body
    params = random_params(body, batch_size=1, scale=0.1, expression=False)
    params.expression[0, :8] = 0.6  # a strong combination of facial actions
    fitter, poser, scan, targets, conf, _ = _scene(body, params, expressions=True)
    start = FitState(poser.rotations_of(params).float(), params.transl.float(),
                     torch.zeros(1, body.n_expression), torch.zeros(body.n_shape))  # fmt: skip
    face = fitter.face_vertices
    stages = _shape_stages(0.3)
    assert "expression" in stages[0].free
    kept = _moved(fitter, poser, start, stages, targets, conf, scan, face)
    neutral = [replace(s, free=tuple(f for f in s.free if f != "expression")) for s in stages]
    bent = _moved(fitter, poser, start, neutral, targets, conf, scan, face)
    # measured: 0.05 against 0.22 mm
    assert kept < 0.1 and kept < 0.5 * bent, (kept, bent)


def test_a_misfitted_hand_does_not_bend_the_shape(anny_body):
    body = anny_body
    params = random_params(body, batch_size=1, scale=0.1, expression=False)
    fitter, poser, scan, targets, conf, _ = _scene(body, params)
    wrong = replace(params, left_hand_pose=params.left_hand_pose + 0.6)  # every finger 0.6 rad off
    start = FitState(poser.rotations_of(wrong).float(), params.transl.float(),
                     torch.zeros(1, 0), torch.zeros(body.n_shape))  # fmt: skip
    stages = _shape_stages(0.3)
    kept = _moved(fitter, poser, start, stages, targets, conf, scan)
    full = [replace(s, part_weights=(1.0, 1.0, 1.0, 1.0)) for s in stages]
    bent = _moved(fitter, poser, start, full, targets, conf, scan)
    # measured: 0.001 against 1.3 mm
    assert kept < 0.1 and bent > 0.5, (kept, bent)
