"""Re-making landmark definitions from a subject's own fits (recalibrate_landmarks)."""

import numpy as np
import torch

from tests.conftest import random_params
from xavatar.fitting.landmarks import fit_regressor
from xavatar.register.calibrate import recalibrate_landmarks


def test_recalibration_recovers_definitions_shifted_on_the_subject(anny_body):
    """The detector's points sit 2 cm from where the canonical calibration put them, the
    same way on the body in every pose: carried back through the (known) fits and fitted
    again, the definitions move there; a landmark seen in one frame only keeps its row."""
    body = anny_body
    rng = np.random.default_rng(0)
    cano = body.canonical()
    v, j = cano.vertices[0].numpy(), cano.joints[0].numpy()
    names = [f"p{i}" for i in range(30)]
    picks = v[rng.choice(len(v), 30, replace=False)]
    old = fit_regressor(names, picks, v, j)
    # the subject's definitions: 2 cm out along each point's outward direction from the centre
    centre = v.mean(0)
    out = (picks - centre) / np.linalg.norm(picks - centre, axis=1, keepdims=True)
    truth = fit_regressor(names, picks + 0.02 * out, v, j)
    params = random_params(body, batch_size=3, scale=0.3, expression=False)
    with torch.no_grad():
        posed = body(params)
        seen = truth(posed.vertices, posed.joints).numpy()
    seen[1:, 0] = np.nan  # landmark 0 found in the first frame only
    new, report = recalibrate_landmarks(body, old, list(seen), posed.bone_transforms)
    with torch.no_grad():
        before = old(cano.vertices, cano.joints)[0].numpy()
        after = new(cano.vertices, cano.joints)[0].numpy()
        wanted = truth(cano.vertices, cano.joints)[0].numpy()
    error = np.linalg.norm(after - wanted, axis=1)[1:] * 1000
    assert np.linalg.norm(before - wanted, axis=1)[1:].mean() > 0.015
    # measured: 1.6 mm mean, 7.7 max (the nearest vertex's blend is not the regressor's own)
    assert error.mean() < 2.5 and error.max() < 10.0, error
    assert torch.equal(new.index[0], old.index[0]) and torch.equal(new.weight[0], old.weight[0])
    assert report["landmarks"] == 29 and 15 < report["shift_mm_mean"] < 25, report
    # the new definitions reproduce what the detector saw in each pose
    with torch.no_grad():
        again = new(posed.vertices, posed.joints).numpy()
    assert np.linalg.norm(again[:, 1:] - seen[:, 1:], axis=-1).mean() * 1000 < 3.0
