"""Shape estimation's schedule: started at the true pose and shape, one round stays there even
when the landmarks carry a detector-like bias (issue 13: at the former landmark weight the
bias pulled the shape off; the scan surface alone has no gradient there)."""

from dataclasses import replace

import numpy as np
import torch

from tests.conftest import random_params
from tests.fitting.test_fit import _landmarks
from xavatar.fitting.fit import FitState, Fitter, ScanTarget
from xavatar.fitting.poser import Poser
from xavatar.register.pipeline import _shape_stages


def test_a_shape_round_from_the_truth_stays_there_against_biased_landmarks(anny_body):
    body = anny_body
    truth_shape = body.subject_shape[0].clone()
    reg, _, _ = _landmarks(body, count=40)
    count = reg.weight.shape[0]
    rng = np.random.default_rng(0)
    params = random_params(body, batch_size=1, scale=0.1, expression=False)
    with torch.no_grad():
        posed = body(params)
        # every landmark 2 cm off in its own direction, as MediaPipe's are on clean renders
        bias = rng.normal(size=(count, 3))
        bias = 0.02 * bias / np.linalg.norm(bias, axis=1, keepdims=True)
        targets = reg(posed.vertices, posed.joints) + torch.from_numpy(bias).float()
    conf = torch.ones(targets.shape[:2])
    groups = dict(zip(("body", "left_hand", "right_hand", "face"),
                      np.array_split(np.arange(count), 4), strict=True))  # fmt: skip
    poser = Poser(body, shape=truth_shape, shape_step=0.05, expressions=False)
    fitter = Fitter(body, poser, reg, groups, shape_bounds=(0.0, 1.0))
    scan = ScanTarget.from_mesh(posed.vertices[0].numpy(), body.faces.numpy(), 3000)
    start = FitState(poser.rotations_of(params).float(), params.transl.float(),
                     torch.zeros(1, 0), torch.zeros(body.n_shape))  # fmt: skip

    def moved(stages) -> float:
        """Mean canonical vertex distance (mm) of the fitted shape from the true one."""
        state, _ = fitter.run(start, stages, targets, conf, [scan])
        offset = (poser.shape_center + state.shape_offset).clamp(0, 1) - poser.shape_center
        shift = torch.einsum("s,svc->vc", offset, poser.shape_basis)  # linear about the truth
        return float(shift.norm(dim=-1).mean()) * 1e3

    stages = _shape_stages(0.3)
    kept = moved(stages)
    # the same round with the landmarks weighted as the surface (the former 0.2 is between)
    strong = moved([replace(s, landmarks={g: 1.0 for g in groups}) for s in stages])
    assert kept < 1.0, kept
    assert strong > 2.0 * kept and strong > 1.0, (kept, strong)  # the check sees a bias
